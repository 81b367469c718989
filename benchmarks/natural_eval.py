"""Naturalness of held-out clips: the ground truth and the model's motion (default settings, the
clip's true start and betas pinned), each scored with ``naturalness_metrics`` and the hold
measure. One JSON line per clip and setting is appended to ``--out`` (resumable); generated
motions are saved beside it (``--motions``; an existing motion file there is scored, not
regenerated). ``--markdown`` prints the means as a table.

    python benchmarks/natural_eval.py --data DIR --split test_objects --clips 24 --out out/natural.jsonl
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

COLS = [("reach_start_cm", "{:.1f}"), ("reach_peak_frac", "{:.2f}"), ("gaze_deg", "{:.0f}"), ("lean_back_deg", "{:.1f}"),
        ("lean_side_deg", "{:.1f}"),
        ("joint_out_of_range_pct", "{:.2f}"), ("joint_excess_max_deg", "{:.0f}"), ("pops", "{:.2f}"),
        ("ang_acc_p99", "{:.0f}"), ("elbow_flex_deg", "{:.0f}"), ("mouth_cm", "{:.1f}"), ("steps", "{:.2f}"),
        ("foot_skate_planted_mm_s", "{:.1f}"), ("jerk", "{:.1f}"), ("hold_ratio", "{:.3f}"), ("contact_f1", "{:.3f}"),
        ("hand_penetration_p95_mm", "{:.2f}"), ("in_grasp_sliding_mm_s", "{:.1f}"), ("seconds", "{:.1f}")]


def table(rows: list[dict]) -> list[str]:
    lines = []
    for split in sorted({r["split"] for r in rows}):
        for setting in sorted({r["setting"] for r in rows if r["split"] == split}, key=lambda s: s != "truth"):
            sel = [r for r in rows if r["split"] == split and r["setting"] == setting]
            cells = []
            for k, f in COLS:
                v = np.array([r.get(k, np.nan) for r in sel], float)
                cells.append(f.format(np.nanmean(v)) if np.isfinite(v).any() else "")
            reach = np.array([r.get("reach_start_cm", np.nan) for r in sel], float)
            rf = reach[np.isfinite(reach)]
            cells.append(f"{int((rf >= 10).sum())}/{len(rf)}")
            lines.append(f"| {split} | {setting} | {len(sel)} | " + " | ".join(cells) + " |")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="test_objects")
    ap.add_argument("--clips", type=int, default=24)
    ap.add_argument("--clip-seed", type=int, default=0)
    ap.add_argument("--model", default=None, help="model folder (default: the bundled model)")
    ap.add_argument("--setting", default="model", help="name of the generated rows")
    ap.add_argument("--truth-only", action="store_true", help="score only the ground-truth clips")
    ap.add_argument("--motions", default=None, help="folder of generated motions (default: beside --out)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args(argv)
    out = Path(args.out)
    done = [json.loads(l) for l in out.read_text().splitlines()] if out.exists() else []
    if args.markdown:
        print("| split | motion | clips | " + " | ".join(k for k, _ in COLS) + " | reach >= 10 cm |")
        print("|" + "---|" * (len(COLS) + 4))
        print("\n".join(table(done)))
        return 0
    from diffgrasp_core.api import GraspMotion, GraspRequest, cached_sdf, generate, get_body, get_model
    from diffgrasp_core.api import load_motion_npz
    from diffgrasp_core.data.clips import read_dataset
    from diffgrasp_core.evaluation import _start, geometry_of, test_clips
    from diffgrasp_core.geometry import load_object
    from diffgrasp_core.metrics import paper_metrics, plausibility_metrics
    from diffgrasp_core.naturalness import naturalness_metrics

    motions = Path(args.motions) if args.motions else out.parent / (out.stem + "_motions")
    idx = read_dataset(args.data)
    clips = test_clips(args.data, args.split, args.clips, seed=args.clip_seed)
    body = get_body(None, "neutral")
    have = {(r["split"], r["clip"], r["setting"]) for r in done}
    out.parent.mkdir(parents=True, exist_ok=True)

    def score(poses, transl, betas, g, sdf, c, truth=None):
        m = geometry_of(body, poses, transl, betas, g, c.obj_rot, c.obj_transl, sdf)
        row = plausibility_metrics(m)
        row.update(naturalness_metrics(m))
        if truth is not None:  # a generated motion: also the paper's metrics against the clip
            row.update(paper_metrics(m, truth))
        return row

    for i, c in enumerate(clips):
        g = load_object(idx.object_path(c.object_id), name=c.object_id)
        sdf = cached_sdf(g)
        rows = []
        truth = geometry_of(body, c.poses, c.transl, c.betas, g, c.obj_rot, c.obj_transl, sdf)
        if (args.split, c.clip_id, "truth") not in have:
            row = plausibility_metrics(truth)
            row.update(naturalness_metrics(truth))
            rows.append({"setting": "truth", "program": str(c.extra.get("program", "")), **row})
        if not args.truth_only and (args.split, c.clip_id, args.setting) not in have:
            f = motions / f"{args.split}_{c.clip_id}_{args.setting}.npz"
            dt = float("nan")
            if f.exists():
                d = load_motion_npz(f)
                poses, trans, betas = d["poses"].reshape(-1, 55, 3), d["trans"], d["betas"]
            else:
                get_model(args.model)
                M = np.tile(np.eye(4), (c.frames, 1, 1))
                M[:, :3, :3], M[:, :3, 3] = c.obj_rot, c.obj_transl
                req = GraspRequest(fps=15.0, matrices=M, mesh=g, betas=tuple(float(b) for b in c.betas),
                                   start=_start(c, body), seed=i, model=args.model)
                t0 = time.perf_counter()
                mo: GraspMotion = generate(req)
                dt = time.perf_counter() - t0
                mo.save(f)
                poses, trans, betas = mo.poses.reshape(-1, 55, 3), mo.trans, mo.betas
            rows.append({"setting": args.setting, "program": str(c.extra.get("program", "")), "seconds": dt,
                         **score(poses, trans, betas, g, sdf, c, truth)})
        with out.open("a") as fh:
            for r in rows:
                fh.write(json.dumps({"split": args.split, "clip": c.clip_id, "object": c.object_id, "clip_index": i,
                                     **{k: (float(v) if isinstance(v, (int, float, np.floating)) else v)
                                        for k, v in r.items()}}) + "\n")
        print(f"[{i + 1}/{len(clips)}] {c.clip_id} {c.object_id}: " + ", ".join(
            f"{r['setting']} reach {r['reach_start_cm']:.1f} gaze {r['gaze_deg']:.0f} lean {r['lean_back_deg']:.1f}"
            for r in rows), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
