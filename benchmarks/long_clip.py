"""Time and peak memory of long and dense requests, per stage:
python benchmarks/long_clip.py [--minutes 1 3 10] [--fps 30] [--dense]

Each clip is a mug-sized cylinder that rests, is lifted, moved about in front of the body for
the clip's length and put down. Wall and CPU time (the CPU time of both cores together: on a
loaded machine the wall time grows, the CPU time hardly). The peak resident memory is read per stage (the kernel's
high-water mark, reset at each stage's start through /proc/self/clear_refs). ``--dense`` also
runs the 1 s, 100,000-frame request (fps 1e5)."""
import argparse
import math
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from diffgrasp_core.api import GraspRequest, RequestError, generate  # noqa: E402


def _rss_mib(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _reset_peak() -> None:
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass


def cylinder(r=0.04, h=0.11, n=24):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([r * np.cos(a), r * np.sin(a)], 1)
    v = np.concatenate([np.c_[ring, np.zeros(n)], np.c_[ring, np.full(n, h)], [[0, 0, 0], [0, 0, h]]])
    f = []
    for i in range(n):
        j = (i + 1) % n
        f += [[i, j, n + j], [i, n + j, n + i], [2 * n, j, i], [2 * n + 1, n + i, n + j]]
    return v, np.array(f)


def motion(seconds: float, fps: float) -> np.ndarray:
    """(T, 4, 4): rest 0.8 s, lift over 1 s, wander in front of the chest, put down in the last 1.5 s."""
    T = int(round(seconds * fps)) + 1
    t = np.arange(T) / fps
    base = np.array([0.45, 0.0, 0.75])
    up = np.clip((t - 0.8) / 1.0, 0, 1) * np.clip((seconds - t - 0.2) / 1.3, 0, 1)
    s = up * up * (3 - 2 * up)
    pos = base + s[:, None] * np.stack([-0.1 + 0.06 * np.sin(0.7 * t), 0.15 * np.sin(0.4 * t),
                                        0.3 + 0.08 * np.sin(0.9 * t)], 1)
    M = np.tile(np.eye(4), (T, 1, 1))
    M[:, :3, 3] = pos
    return M


def run(seconds: float, fps: float, steps: int | None = None) -> dict:
    v, f = cylinder()
    req = GraspRequest(fps=fps, matrices=motion(seconds, fps), vertices=v, faces=f, name="cup", steps=steps,
                       max_duration=max(900.0, seconds))
    peaks: dict = {}
    state = {"stage": None}

    def progress(frac, stage):
        if stage != state["stage"]:
            if state["stage"] is not None:
                peaks[state["stage"]] = max(peaks.get(state["stage"], 0), _rss_mib("VmHWM"))
            _reset_peak()
            state["stage"] = stage

    _reset_peak()
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        m = generate(req, progress=progress)
        err = None
    except RequestError as e:
        m, err = None, str(e)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    if state["stage"] is not None:
        peaks[state["stage"]] = max(peaks.get(state["stage"], 0), _rss_mib("VmHWM"))
    return {"seconds": seconds, "fps": fps, "wall_s": wall, "cpu_s": cpu, "error": err, "peak_mib": max(peaks.values() or [0]),
            "stages": peaks, "timings": None if m is None else m.timings}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, nargs="*", default=[1, 3, 10])
    ap.add_argument("--fps", type=float, default=30)
    ap.add_argument("--dense", action="store_true", help="also 1 s at fps 1e5")
    ap.add_argument("--steps", type=int, default=None, help="sampler steps (default: the fast sampler's)")
    a = ap.parse_args()
    cases = [(60 * m, a.fps) for m in a.minutes] + ([(1.0, 1e5)] if a.dense else [])
    for sec, fps in cases:
        r = run(sec, fps, a.steps)
        top = sorted(r["stages"].items(), key=lambda kv: -kv[1])[:3]
        print(f"{sec / 60:6.2f} min at {fps:g} fps: {r['wall_s']:7.1f} s wall, {r['cpu_s']:7.1f} s CPU, "
              f"peak {r['peak_mib']:7.0f} MiB"
              + (f"  refused: {r['error']}" if r["error"] else "")
              + "  (" + ", ".join(f"{k} {v:.0f}" for k, v in top) + ")", flush=True)
        if r["timings"]:
            print("    " + ", ".join(f"{k} {v:.1f}" for k, v in r["timings"].items() if v >= 0.5), flush=True)


if __name__ == "__main__":
    main()
