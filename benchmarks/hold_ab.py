"""Before/after of the inference-time finger closure on held-out clips: the same clips and seeds
generated with ``lock_close`` off and on (every other setting default), scored with the paper's
and the plausibility metrics (the hold measure included); the ground-truth clips' hold measure
beside them. One JSON line per clip and setting is appended to ``--out`` (resumable: clips
already there are skipped); ``--summary`` prints the means.

    python benchmarks/hold_ab.py --data DIR --split test_objects --clips 12 --out out/hold_ab.jsonl
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="test_objects")
    ap.add_argument("--clips", type=int, default=12)
    ap.add_argument("--clip-seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    ap.add_argument("--summary", action="store_true", help="print the means of --out and exit")
    ap.add_argument("--markdown", action="store_true", help="print the means of --out as a Markdown table and exit")
    args = ap.parse_args(argv)
    out = Path(args.out)
    done = [json.loads(l) for l in out.read_text().splitlines()] if out.exists() else []
    if args.markdown:
        cols = [("hold_ratio", "{:.3f}"), ("hold_longest_unheld", "{:.1f}"), ("hold_parts", "{:.2f}"),
                ("hold_two_hand_ratio", "{:.3f}"), ("hold_handover_ratio", "{:.3f}"), ("hands_through_surface_mm", "{:.1f}"),
                ("contact_f1", "{:.3f}"), ("hands_jpe", "{:.2f}"), ("hand_penetration_p95_mm", "{:.2f}"),
                ("collision_pct", "{:.4f}"), ("in_grasp_sliding_mm_s", "{:.1f}"), ("seconds", "{:.1f}")]
        names = {"truth": "ground truth (generator)", "close_off": "closure off", "close_on": "closure on (default)"}
        for split in sorted({r["split"] for r in done}):
            for setting in ("truth", "close_off", "close_on"):
                rows = [r for r in done if r["split"] == split and r["setting"] == setting]
                if not rows:
                    continue
                cells = [fmt.format(float(np.mean([r[k] for r in rows]))) if k in rows[0] else "" for k, fmt in cols]
                print(f"| {split} | {names[setting]} | {len(rows)} | " + " | ".join(cells) + " |")
        return 0
    if args.summary:
        for split in sorted({r["split"] for r in done}):
            for setting in ("truth", "close_off", "close_on"):
                rows = [r for r in done if r["split"] == split and r["setting"] == setting]
                if rows:
                    keys = [k for k in rows[0] if isinstance(rows[0][k], (int, float)) and k != "clip_index"]
                    print(split, setting, len(rows), {k: round(float(np.mean([r[k] for r in rows])), 4) for k in keys})
        return 0
    from diffgrasp_core.api import GraspRequest, cached_sdf, generate, get_body, get_model
    from diffgrasp_core.data.clips import read_dataset
    from diffgrasp_core.evaluation import _start, geometry_of, score_clip, test_clips
    from diffgrasp_core.geometry import load_object
    from diffgrasp_core.metrics import hold_metrics

    idx = read_dataset(args.data)
    clips = test_clips(args.data, args.split, args.clips, seed=args.clip_seed)
    body = get_body(None, "neutral")
    get_model(None)
    have = {(r["split"], r["clip"], r["setting"]) for r in done}
    out.parent.mkdir(parents=True, exist_ok=True)
    for i, c in enumerate(clips):
        g = load_object(idx.object_path(c.object_id), name=c.object_id)
        sdf = cached_sdf(g)
        rows = []
        if (args.split, c.clip_id, "truth") not in have:
            truth = geometry_of(body, c.poses, c.transl, c.betas, g, c.obj_rot, c.obj_transl, sdf)
            rows.append({"setting": "truth", **hold_metrics(truth)})
        M = np.tile(np.eye(4), (c.frames, 1, 1))
        M[:, :3, :3], M[:, :3, 3] = c.obj_rot, c.obj_transl
        for setting, close in (("close_off", False), ("close_on", True)):
            if (args.split, c.clip_id, setting) in have:
                continue
            req = GraspRequest(fps=15.0, matrices=M, mesh=g, betas=tuple(float(b) for b in c.betas),
                               start=_start(c, body), seed=i, options={"lock_close": close})
            t0 = time.perf_counter()
            m = generate(req)
            dt = time.perf_counter() - t0
            row = score_clip(body, c, g, sdf, m.poses.reshape(-1, 55, 3), m.trans, m.betas, dt)
            row.update(setting=setting, lock_s=m.timings.get("lock", 0.0))
            rows.append(row)
            m.save(out.parent / "hold_ab" / f"{args.split}_{c.clip_id}_{setting}.npz")
        with out.open("a") as f:
            for r in rows:
                f.write(json.dumps({"split": args.split, "clip": c.clip_id, "object": c.object_id, "clip_index": i,
                                    **{k: (float(v) if isinstance(v, (int, float, np.floating)) else v)
                                       for k, v in r.items()}}) + "\n")
        print(f"[{i + 1}/{len(clips)}] {c.clip_id} {c.object_id}: " + ", ".join(
            f"{r['setting']} hold {r['hold_ratio']:.2f}" for r in rows), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
