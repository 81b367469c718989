"""The evaluation report: python benchmarks/evaluation_report.py --data DIR [--model M] [--clips 12]
    [--ablation "NAME=RUN_FOLDER" ...] [--baselines DIR] [--skip ROW ...] [--merge EARLIER.json ...]

Rows (methods) x the paper's eight metrics (Table 1 layout) on both held-out splits (unseen
objects, unseen subjects), then the plausibility metrics and the sampling time; plus the
simplified-input experiment (unseen objects driven by 6 keyframes with slerp between). Writes
JSON (--json) and the markdown tables (--md) that docs/EVALUATION.md is made from."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from diffgrasp_core.evaluation import (PAPER_KEYS, PLAUS_KEYS, evaluate, ground_truth_plausibility,  # noqa: E402
                                       retrieval_baseline, teacher_baseline)
from diffgrasp_core.naturalness import NATURAL_KEYS  # noqa: E402

PAPER_HEAD = ("Hands JPE (cm)", "MPJPE (cm)", "MPVPE (cm)", "FS", "Coll. %", "Depth (cm)", "Contact F1", "C. dist (cm)")
PLAUS_HEAD = ("pen. mean (mm)", "pen. p95 (mm)", "support", "sliding (mm/s)", "foot skate", "floor (mm)",
              "body-obj (mm)", "jerk (m/s^3)")
NATURAL_HEAD = ("reach start (cm)", "reach peak", "gaze (deg)", "lean back (deg)", "joints out %", "joint excess (deg)",
                "pops", "ang. acc. p99", "elbow (deg)", "mouth (cm)", "steps", "planted skate (mm/s)")


def methods(model, paper_clips, ablations=(), baselines=None):
    rows = {
        "DiffGrasp, guidance (fast, default)": lambda d, s, n: evaluate(d, s, model=model, n_clips=n),
        "DiffGrasp, guidance, 4 candidates (fast)": lambda d, s, n: evaluate(d, s, model=model, n_clips=n, samples=4),
        "DiffGrasp, guidance, no grasp lock (fast)": lambda d, s, n: evaluate(d, s, model=model, n_clips=n,
                                                                               options={"lock": False}),
        "DiffGrasp, no guidance (fast)": lambda d, s, n: evaluate(d, s, model=model, n_clips=n, guidance=False),
        "DiffGrasp, guidance (paper sampler)": lambda d, s, n: evaluate(d, s, model=model, n_clips=n, limit=paper_clips,
                                                                         sampler="paper"),
        "Nearest-neighbour retrieval": lambda d, s, n: retrieval_baseline(d, s, n),
        "Teacher (the generator, given the object motion)": lambda d, s, n: teacher_baseline(d, s, n),
    }
    for spec in ablations:  # NAME=FOLDER: an ablation model, sampled without guidance as the paper's ablation rows
        name, folder = spec.split("=", 1)
        rows[f"{name} (no guidance)"] = lambda d, s, n, f=folder: evaluate(d, s, model=f, n_clips=n, guidance=False)
    if baselines:
        for m in ("omomo", "omomo-v2", "omomo-v3"):
            rows[m.upper()] = lambda d, s, n, m=m: evaluate(d, s, model=baselines, n_clips=n, method=m)
    return rows


def table(rows: dict, keys, head) -> str:
    out = ["| method | " + " | ".join(head) + " | clips |", "|---" * (len(head) + 2) + "|"]
    for name, r in rows.items():
        out.append(f"| {name} | " + " | ".join(f"{r[k]:.4g}" if k in r else "-" for k in keys)
                   + f" | {r.get('clips', '')} |")
    return "\n".join(out)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", required=True)
    ap.add_argument("--model", default=None)
    ap.add_argument("--clips", type=int, default=12)
    ap.add_argument("--paper-clips", type=int, default=4, help="clips for the slow paper sampler")
    ap.add_argument("--ablation", action="append", default=[], help="NAME=MODEL_FOLDER (repeatable)")
    ap.add_argument("--baselines", default=None, help="the OMOMO stage networks' folder (models/baselines)")
    ap.add_argument("--splits", default="test_objects,test_subjects")
    ap.add_argument("--skip", action="append", default=[], help="a method row to leave out (repeatable, substring)")
    ap.add_argument("--merge", action="append", default=[],
                    help="an earlier report's JSON to start from (repeatable; rows run now replace its rows)")
    ap.add_argument("--tables-only", action="store_true", help="run nothing: the tables of the --merge files")
    ap.add_argument("--json", default="evaluation.json")
    ap.add_argument("--md", default="evaluation.md")
    a = ap.parse_args()
    res: dict = {}
    for f in a.merge:
        for part, rows in json.loads(Path(f).read_text()).items():
            res.setdefault(part, {}).update(rows)
    gt = "Ground truth (the generator's clips)"
    for split in ([] if a.tables_only else a.splits.split(",")):
        res.setdefault(split, {})
        for name, fn in methods(a.model, a.paper_clips, a.ablation, a.baselines).items():
            if any(k in name for k in a.skip):
                continue
            t = time.time()
            res[split][name] = fn(a.data, split, a.clips)
            print(f"{split} | {name}: {time.time() - t:.0f} s  F1 {res[split][name]['contact_f1']:.3f}", flush=True)
        if gt not in res[split]:
            res[split][gt] = ground_truth_plausibility(a.data, split, a.clips)
    main_row = "DiffGrasp, guidance (fast, default)"
    if not a.tables_only and "test_objects" in a.splits and not any(k in "simplified" for k in a.skip) \
            and main_row in res.get("test_objects", {}):
        t = time.time()
        res["simplified"] = {
            "DiffGrasp, guidance, dense object motion": res["test_objects"][main_row],
            "DiffGrasp, guidance, 6 keyframes + slerp": evaluate(a.data, "test_objects", model=a.model,
                                                                  n_clips=a.clips, simplify=6),
            "DiffGrasp, no guidance, 6 keyframes + slerp": evaluate(a.data, "test_objects", model=a.model,
                                                                     n_clips=a.clips, simplify=6, guidance=False),
        }
        print(f"simplified: {time.time() - t:.0f} s", flush=True)
    Path(a.json).write_text(json.dumps(res, indent=1))
    md = []
    for split, title in (("test_objects", "Unseen objects"), ("test_subjects", "Unseen body shapes")):
        if split not in res:
            continue
        res[split] = {**{k: v for k, v in res[split].items() if k != gt}, **({gt: res[split][gt]} if gt in res[split] else {})}
        rows = {k: v for k, v in res[split].items() if "contact_f1" in v}
        md += [f"### {title}: the paper's metrics (Table 1 layout)", "", table(rows, PAPER_KEYS, PAPER_HEAD), "",
               f"### {title}: plausibility and time", "",
               table(res[split], PLAUS_KEYS + ("seconds_per_10s",), PLAUS_HEAD + ("s per 10 s",)), "",
               f"### {title}: naturalness", "",
               table({k: v for k, v in res[split].items() if NATURAL_KEYS[0] in v}, NATURAL_KEYS, NATURAL_HEAD), ""]
    if "simplified" in res:
        md += ["### Simplified input (unseen objects)", "", table(res["simplified"], PAPER_KEYS, PAPER_HEAD), ""]
    Path(a.md).write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
