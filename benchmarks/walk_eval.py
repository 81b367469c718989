"""Carries across a room, keyed as an animator would (eased keys at 30 fps), generated with the
bundled model; per clip the walking, holding and motion metrics, a top-down footprint plot and
the motions (for ``body_sheet.py`` / ``hand_sheet.py``):

    python benchmarks/walk_eval.py --out out/walk [--plot docs/walk_footprints.png] [--seed 0]

Clips: ``box4m`` a 32 x 24 x 20 cm box lifted from a 75 cm table, carried 4 m in 4 s, set down on
another; ``cup3m`` an 8 cm cup carried 3 m along a curve; ``walk10m`` a 22 cm bottle carried 5 m
out, round a half-turn and 5 m back (13 s).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from diffgrasp_core.api import GraspRequest, generate  # noqa: E402

FPS = 30
KEYS = ("hold_ratio", "hold_longest_unheld", "pelvis_travel_m", "steps", "stride_m", "foot_skate_planted_mm_s",
        "floor_penetration_mm", "pops", "pops_upper_body", "wrist_out_of_range_pct", "gaze_deg", "lean_back_deg",
        "body_object_penetration_max_mm")


def eased(keys):
    """[(frame, (x, y, z), yaw degrees)] -> (T, 4, 4) poses, eased (smoothstep) between keys, as
    Blender's default Bezier keys move."""
    T = keys[-1][0] + 1
    M = np.tile(np.eye(4), (T, 1, 1))
    for (f0, p0, a0), (f1, p1, a1) in zip(keys[:-1], keys[1:]):
        for f in range(f0, f1 + 1):
            u = (f - f0) / max(f1 - f0, 1)
            w = u * u * (3 - 2 * u)
            a = np.radians(a0 + w * (a1 - a0))
            M[f, :3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
            M[f, :3, 3] = np.array(p0) + w * (np.array(p1) - np.array(p0))
    return M


def box4m():
    import trimesh

    m = trimesh.creation.box((0.32, 0.24, 0.2))
    m.apply_translation([0, 0, 0.1])
    return m, eased([(0, (0, 0, 0.75), 0), (20, (0, 0, 0.75), 0), (45, (0, 0, 0.95), 0), (165, (4, 0, 0.95), 0),
                     (185, (4, 0, 0.75), 0), (200, (4, 0, 0.75), 0)])


def cup3m():
    import trimesh
    from scipy.interpolate import CubicSpline

    m = trimesh.creation.cylinder(radius=0.04, height=0.1, sections=32)
    m.apply_translation([0, 0, 0.05])
    M = eased([(0, (0, 0, 0.8), 0), (15, (0, 0, 0.8), 0), (35, (0, 0, 1.0), 0)])
    pts = np.array([(0, 0), (1.0, 0.4), (2.0, 1.3), (2.3, 2.4)])
    s = np.r_[0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    cs = CubicSpline(s, pts, bc_type="natural")
    path = []
    for f in range(35, 176):
        u = (f - 35) / 140
        path.append(np.r_[cs(u * u * (3 - 2 * u) * s[-1]), 1.0])
    end = tuple(path[-1])
    tail = eased([(0, end, 0), (20, end[:2] + (0.8,), 0), (35, end[:2] + (0.8,), 0)])
    mid = np.tile(np.eye(4), (len(path), 1, 1))
    mid[:, :3, 3] = path  # frames 35..175
    P = np.concatenate([M[:35], mid, tail[1:]])
    return m, P


def walk10m():
    import trimesh

    m = trimesh.creation.cylinder(radius=0.035, height=0.22, sections=32)
    m.apply_translation([0, 0, 0.11])
    return m, eased([(0, (0, 0, 0.8), 0), (15, (0, 0, 0.8), 0), (35, (0, 0, 1.0), 0), (180, (5, 0, 1.0), 0),
                     (215, (5.2, 0.6, 1.0), 90), (360, (0.2, 0.6, 1.0), 180), (380, (0.2, 0.6, 0.8), 180),
                     (395, (0.2, 0.6, 0.8), 180)])


CASES = {"box4m": box4m, "cup3m": cup3m, "walk10m": walk10m}


def footprint_plot(rows, path):
    """Top-down: the object's path, the pelvis's, and each foot's plants (ankle at mid-stance)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from diffgrasp_core.api import get_body
    from diffgrasp_core.body import smplx_format as fmt
    from diffgrasp_core.metrics import STEP_LIFT_M, _runs
    from diffgrasp_core.rotations import axis_angle_to_matrix

    J = fmt.JOINT_INDEX
    body = get_body(None, "neutral")
    fig, axes = plt.subplots(1, len(rows), figsize=(5.2 * len(rows), 4.6))
    for ax, (name, z) in zip(np.atleast_1d(axes), rows):
        T = len(z["poses"])
        rm = axis_angle_to_matrix(torch.as_tensor(z["poses"].reshape(T, 55, 3), dtype=torch.float32))
        P = body(rm, torch.as_tensor(z["betas"], dtype=torch.float32)[None],
                 torch.as_tensor(z["trans"], dtype=torch.float32)).joints.numpy()
        ob = z["object_poses"][:, :3, 3]
        ax.plot(ob[:, 0], ob[:, 1], color="tab:blue", lw=2, label="object")
        ax.plot(P[:, 0, 0], P[:, 0, 1], color="0.3", lw=1.2, ls="--", label="pelvis")
        for a, toe, col, lab in ((J["left_ankle"], J["left_foot"], "tab:green", "left foot"),
                                 (J["right_ankle"], J["right_foot"], "tab:red", "right foot")):
            zz = P[:, a, 2]
            planted = zz <= np.percentile(zz, 5) + STEP_LIFT_M
            for k, (s, e) in enumerate(_runs(planted)):
                m = (s + e) // 2
                d = P[m, toe, :2] - P[m, a, :2]
                ax.plot([P[m, a, 0] - 0.6 * d[0], P[m, toe, 0] + 0.3 * d[0]],
                        [P[m, a, 1] - 0.6 * d[1], P[m, toe, 1] + 0.3 * d[1]], color=col, lw=5, alpha=0.8,
                        solid_capstyle="round", label=lab if k == 0 else None)
        ax.set_aspect("equal")
        ax.set_title(name)
        ax.grid(alpha=0.3)
        ax.set_xlabel("x (m)")
    np.atleast_1d(axes)[0].set_ylabel("y (m)")
    np.atleast_1d(axes)[0].legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--plot")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cases", default=",".join(CASES))
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in args.cases.split(","):
        mesh, M = CASES[name]()
        t0 = time.perf_counter()
        m = generate(GraspRequest(fps=FPS, matrices=M, vertices=np.asarray(mesh.vertices),
                                  faces=np.asarray(mesh.faces), name=name, seed=args.seed))
        m.save(out / f"{name}.npz")
        mesh.export(out / f"{name}.ply")
        res = {"clip": name, "seconds": round(time.perf_counter() - t0, 1)}
        res.update({k: round(float(m.metrics.get(k, float("nan"))), 3) for k in KEYS})
        print(json.dumps(res), flush=True)
        with open(out / "results.jsonl", "a") as f:
            f.write(json.dumps(res) + "\n")
        rows.append((name, np.load(out / f"{name}.npz")))
    if args.plot:
        footprint_plot(rows, args.plot)
        print("wrote", args.plot)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
