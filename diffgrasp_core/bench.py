"""``python -m diffgrasp_core bench``: the default sampler against the paper-faithful one.

Two requests on a mug-sized cylinder (the object rests, is lifted, carried and put back): a
30-frame clip at 15 fps (one window) and a 10 s clip at 30 fps (several windows). Each runs with
guidance under both samplers in the same process; printed: wall time, the speed ratio, the
plausibility metrics and their differences, and the process' peak memory.
"""
from __future__ import annotations

import json
import math
import resource
import time

import numpy as np

from .api import GraspRequest, generate


def _quat_z(a: float) -> list[float]:
    return [math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)]


def bench_requests(model: str | None = None) -> dict[str, GraspRequest]:
    import trimesh

    mesh = trimesh.creation.cylinder(radius=0.04, height=0.11, sections=32)
    mesh.apply_translation([0, 0, 0.055])  # origin at the base: it stands on the table
    base = {"vertices": np.asarray(mesh.vertices), "faces": np.asarray(mesh.faces), "model": model}
    table = [0.15, -0.45, 0.78]
    short = [  # 30 frames at 15 fps: rest, lift and move toward the chest
        {"frame": 0, "location": table, "rotation_quaternion": [1, 0, 0, 0]},
        {"frame": 8, "location": table, "rotation_quaternion": [1, 0, 0, 0]},
        {"frame": 29, "location": [0.1, -0.35, 1.05], "rotation_quaternion": _quat_z(0.3)},
    ]
    f = 30  # 10 s at 30 fps
    long = [
        {"frame": 0, "location": table, "rotation_quaternion": [1, 0, 0, 0]},
        {"frame": 1 * f, "location": table, "rotation_quaternion": [1, 0, 0, 0]},
        {"frame": 3 * f, "location": [0.1, -0.35, 1.1], "rotation_quaternion": _quat_z(0.4)},
        {"frame": 5 * f, "location": [-0.1, -0.4, 1.0], "rotation_quaternion": _quat_z(-0.3)},
        {"frame": 7 * f, "location": [0.05, -0.35, 1.2], "rotation_quaternion": _quat_z(0.2)},
        {"frame": 9 * f, "location": [0.2, -0.45, 0.78], "rotation_quaternion": [1, 0, 0, 0]},
        {"frame": 10 * f, "location": [0.2, -0.45, 0.78], "rotation_quaternion": [1, 0, 0, 0]},
    ]
    return {"30 frames": GraspRequest(fps=15.0, keyframes=short, **base),
            "10 s": GraspRequest(fps=30.0, keyframes=long, **base)}


def run_bench(model: str | None = None, quick: bool = False, samplers=("paper", "fast")) -> int:
    reqs = bench_requests(model)
    if quick:
        reqs = {"30 frames": reqs["30 frames"]}
    rows = {}
    generate(reqs["30 frames"])  # warm-up: model and SDF cache loaded once, as in a session
    for name, req in reqs.items():
        for s in samplers:
            req.sampler = s
            t = time.perf_counter()
            m = generate(req)
            wall = time.perf_counter() - t
            rows[(name, s)] = {"wall_s": wall, **m.metrics, "timings": m.timings}
            print(f"{name:10s} {s:6s} {wall:7.2f} s   support {m.metrics['support_ratio']:.3f}  "
                  f"penetration p95 {m.metrics['hand_penetration_p95_mm']:.2f} mm  "
                  f"sliding {m.metrics['in_grasp_sliding_mm_s']:.1f} mm/s", flush=True)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak memory (max RSS) {peak:.0f} MB")
    for name in reqs:
        if (name, "paper") in rows and (name, "fast") in rows:
            p, f = rows[(name, "paper")], rows[(name, "fast")]
            print(f"{name}: fast is {p['wall_s'] / f['wall_s']:.1f}x faster than paper")
            for k in ("support_ratio", "hand_penetration_mean_mm", "hand_penetration_p95_mm", "in_grasp_sliding_mm_s",
                      "foot_skating", "floor_penetration_mm", "jerk"):
                print(f"    {k:28s} paper {p[k]:9.4g}  fast {f[k]:9.4g}")
    print(json.dumps({f"{a}|{b}": v for (a, b), v in rows.items()}, default=float))
    return 0
