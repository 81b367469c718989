"""Measure guidance schedules and samplers on held-out clips (unseen objects) with a trained model.

  python benchmarks/sampling_schedules.py --data data/synth_v4 --model models/diffgrasp_small --clips 8

Each variant generates every clip (true start and betas pinned), and reports the paper's metrics
against the ground truth, the plausibility metrics and the time. Also measures long-clip seams:
the joint speed and acceleration at the first free frame after each window's imposed overlap,
relative to the clip's own 95th percentile. Prints a markdown table and writes JSON (--out)."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from diffgrasp_core.evaluation import evaluate  # noqa: E402

VARIANTS = {
    "paper": dict(sampler="paper"),
    "fast, no guidance": dict(guidance=False),
    "fast (default)": dict(),
    "fast, guidance lr 1e-3": dict(options={"guide_gs_lr": 1e-3, "guide_ho_lr": 1e-3, "guide_feet_lr": 1e-3}),
    "fast, guidance lr 1e-2": dict(options={"guide_gs_lr": 1e-2, "guide_ho_lr": 1e-2, "guide_feet_lr": 1e-2}),
    "fast, 15 iterations": dict(options={"guide_gs_iters": 15, "guide_ho_iters": 15, "guide_feet_iters": 15}),
    "fast, 60 iterations": dict(options={"guide_gs_iters": 60, "guide_ho_iters": 60, "guide_feet_iters": 60}),
    "fast, lambda_ho 0.3": dict(options={"guide_lambda_ho": 0.3}),
    "fast, lambda_ho 3": dict(options={"guide_lambda_ho": 3.0}),
    "fast, re-guide last x0": dict(options={"reguide_last": True}),
    "fast, sequential terms": dict(options={"guide_combined": False}),
    "fast, 20 steps": dict(options={"steps": 20}),
    "fast, 100 steps": dict(options={"steps": 100}),
    "fast, DDIM eta 0": dict(options={"eta": 0.0}),
    "fast, anchor first": dict(options={"guide_gs_anchor": "first"}),
    "fast, anchor mean": dict(options={"guide_gs_anchor": "mean"}),
    "fast, anchor mean, smooth 30": dict(options={"guide_gs_anchor": "mean", "guide_smooth_weight": 30.0}),
    "fast, anchor mean, smooth 300": dict(options={"guide_gs_anchor": "mean", "guide_smooth_weight": 300.0}),
    "fast, anchor mean, G_GS moves the root": dict(options={"guide_gs_anchor": "mean", "guide_gs_root": True}),
    "fast, anchor mean, lr 1e-3, 60 it": dict(options={"guide_gs_anchor": "mean", "guide_gs_lr": 1e-3, "guide_ho_lr": 1e-3,
                                                        "guide_feet_lr": 1e-3, "guide_gs_iters": 60, "guide_ho_iters": 60,
                                                        "guide_feet_iters": 60}),
    "fast, anchor mean, smooth 30, blend 5": dict(options={"guide_gs_anchor": "mean", "guide_smooth_weight": 30.0,
                                                             "blend_frames": 5}),
    "default + G_HO moves the arm": dict(options={"guide_ho_arm": True}),
    "default + G_HO moves the arm, lr 1e-3 x 60": dict(options={"guide_ho_arm": True, "guide_gs_lr": 1e-3, "guide_ho_lr": 1e-3,
                                                               "guide_feet_lr": 1e-3, "guide_gs_iters": 60,
                                                               "guide_ho_iters": 60, "guide_feet_iters": 60}),
    "default + hand shape held (1)": dict(options={"guide_gs_fingers": 1.0}),
    "default + hand shape held (10)": dict(options={"guide_gs_fingers": 10.0}),
    "default + arm + hand shape held (10)": dict(options={"guide_gs_fingers": 10.0, "guide_ho_arm": True}),
    # the grasp lock (on by default) removes what guidance leaves: are fewer iterations enough?
    "fast, 20 iterations": dict(options={"guide_gs_iters": 20, "guide_ho_iters": 20, "guide_feet_iters": 20}),
    "fast, 10 iterations": dict(options={"guide_gs_iters": 10, "guide_ho_iters": 10, "guide_feet_iters": 10}),
    "fast, smooth 100": dict(options={"guide_smooth_weight": 100.0}),
    "fast, 15 iterations, smooth 100": dict(options={"guide_gs_iters": 15, "guide_ho_iters": 15, "guide_feet_iters": 15,
                                                     "guide_smooth_weight": 100.0}),
    "fast, 30 steps": dict(options={"steps": 30}),
    "fast, 30 iterations (the earlier default)": dict(options={"guide_gs_iters": 30, "guide_ho_iters": 30,
                                                             "guide_feet_iters": 30}),
    "fast, 30 iterations, lock without settling or support": dict(options={
        "guide_gs_iters": 30, "guide_ho_iters": 30, "guide_feet_iters": 30, "lock_settle": None, "lock_support": 0}),
    "fast, lock without settling or support": dict(options={"lock_settle": None, "lock_support": 0}),
    "fast, lock without settling": dict(options={"lock_settle": None}),
    "fast, lock without support": dict(options={"lock_support": 0}),
    "fast, lock without leaning": dict(options={"lock_lean": False}),
    "fast, G_HO contact plan 7 cm": dict(options={"guide_contact_threshold": 0.07}),
    "fast, G_HO contact plan 5 cm": dict(options={"guide_contact_threshold": 0.05}),
    "fast, no cross-fade (all overlap imposed)": dict(options={"blend_frames": 0}),
    "fast, no guidance, blend 5": dict(guidance=False, options={"blend_frames": 5}),
    "fast, body betas0 +2 (tall)": dict(betas=(2.0,) + (0.0,) * 9),
    "fast, body betas0 -2 (short)": dict(betas=(-2.0,) + (0.0,) * 9),
    "fast, no guidance, betas0 +2": dict(guidance=False, betas=(2.0,) + (0.0,) * 9),
    "fast, no guidance, betas0 -2": dict(guidance=False, betas=(-2.0,) + (0.0,) * 9),
}
SHOW = ("contact_f1", "hands_jpe", "mpjpe", "collision_pct", "contact_dist", "foot_sliding", "hand_penetration_p95_mm",
        "support_ratio", "in_grasp_sliding_mm_s", "floor_penetration_mm", "seconds_per_10s")


def seams(model: str, data: str, n: int = 3, guidance: bool = True, options: dict | None = None) -> dict:
    """Seam smoothness on long generated clips (15 Hz): speed/acceleration at the first free frame
    of each window over the clip's 95th percentile (<= 1 means no visible seam)."""
    import torch

    from diffgrasp_core.api import GraspRequest, generate, get_body
    from diffgrasp_core.data.clips import read_dataset
    from diffgrasp_core.evaluation import _start, test_clips
    from diffgrasp_core.geometry import load_object
    from diffgrasp_core.rotations import axis_angle_to_matrix
    from diffgrasp_core.sampling import FAST, window_starts

    idx = read_dataset(data)
    body = get_body(None, "neutral")
    ratios_v, ratios_a = [], []
    for c in test_clips(data, "test_objects", n, seed=1):
        g = load_object(idx.object_path(c.object_id))
        M = np.tile(np.eye(4), (c.frames, 1, 1))
        M[:, :3, :3], M[:, :3, 3] = c.obj_rot, c.obj_transl
        m = generate(GraspRequest(fps=15.0, matrices=M, mesh=g, betas=tuple(c.betas), model=model, start=_start(c, body),
                                  guidance=guidance, options=dict(options or {})))
        with torch.no_grad():
            J = body(axis_angle_to_matrix(torch.as_tensor(m.poses.reshape(-1, 55, 3), dtype=torch.float32)),
                     torch.as_tensor(m.betas)[None], torch.as_tensor(m.trans, dtype=torch.float32)).joints.numpy()
        v = np.linalg.norm(np.diff(J, axis=0), axis=-1).mean(1) * 15  # (T-1,) mean joint speed
        a = np.linalg.norm(np.diff(J, 2, axis=0), axis=-1).mean(1) * 225
        st = window_starts(c.frames, 30, FAST.overlap)
        prev_end = [s0 + 30 for s0 in st[:-1]]
        p95v, p95a = np.percentile(v, 95), np.percentile(a, 95)
        for s0, pe in zip(st[1:], prev_end):
            # the whole overlap zone: from the window's first frame to the first frame after it
            zone_v = v[max(s0 - 1, 0):min(pe + 1, len(v))]
            zone_a = a[max(s0 - 2, 0):min(pe + 1, len(a))]
            ratios_v.append(float(zone_v.max() / p95v))
            ratios_a.append(float(zone_a.max() / p95a))
    # reference: the same ratios at non-seam positions would be about the fraction of frames over the p95
    return {"seams": len(ratios_v), "speed_ratio_max": max(ratios_v, default=0), "speed_ratio_mean": float(np.mean(ratios_v)),
            "accel_ratio_max": max(ratios_a, default=0), "accel_ratio_mean": float(np.mean(ratios_a))}


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", required=True)
    ap.add_argument("--model", default=None)
    ap.add_argument("--clips", type=int, default=8)
    ap.add_argument("--split", default="test_objects")
    ap.add_argument("--clip-seed", type=int, default=0, help="which seeded subset of the split's clips")
    ap.add_argument("--variants", default=None, help="names separated by | (default: all)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--seams", action="store_true")
    args = ap.parse_args()
    names = args.variants.split("|") if args.variants else list(VARIANTS)
    res = {}
    for name in names:
        kw = dict(VARIANTS[name])  # options: SamplerConfig fields, guide_* for GuidanceConfig's
        t = time.time()
        res[name] = evaluate(args.data, args.split, model=args.model, n_clips=args.clips, clip_seed=args.clip_seed, **kw)
        print(f"{name}: {time.time() - t:.0f} s", {k: round(res[name][k], 4) for k in SHOW}, flush=True)
    print("\n| variant | " + " | ".join(SHOW) + " |")
    print("|---" * (len(SHOW) + 1) + "|")
    for name, r in res.items():
        print(f"| {name} | " + " | ".join(f"{r[k]:.4g}" for k in SHOW) + " |")
    if args.seams:
        for name in names:
            kw = VARIANTS[name]
            if kw.get("sampler") == "paper" or "betas" in kw:
                continue
            res[f"seams: {name}"] = seams(args.model, args.data, guidance=kw.get("guidance", True), options=kw.get("options"))
            print(f"seams ({name}):", res[f"seams: {name}"], flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
