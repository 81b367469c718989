"""Does generation leave other Python threads running, and does it stop when cancelled?
python benchmarks/responsive.py [--grid 1000] [--seconds 3]

The add-on runs ``generate`` in a worker thread while Blender's UI keeps drawing and listens for
Esc; this measures both with a dense object: a capsule of ``--grid`` x ``--grid`` vertices (1,000:
a million vertices, two million triangles) lifted after a second of rest, the bundled model,
default settings.

1. Responsiveness: the main thread ticks every 10 ms while ``generate`` runs in a worker thread;
   the longest gap between ticks per stage is what the UI would freeze for.
2. Cancel: for each stage, a fresh run whose cancel event is set as that stage begins; the time
   from the event to ``Cancelled`` reaching the caller.
"""
import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from diffgrasp_core.api import GraspRequest, generate  # noqa: E402
from diffgrasp_core.guidance import Cancelled  # noqa: E402


def capsule(n: int):
    """(vertices, faces) of an n x n vertex grid on a 9 cm x 15 cm capsule, closed by two fans."""
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ph = np.linspace(0.02, np.pi - 0.02, n)
    P, TH = np.meshgrid(ph, th, indexing="ij")
    V = np.stack([np.sin(P) * np.cos(TH) * 0.045, np.sin(P) * np.sin(TH) * 0.045, np.cos(P) * 0.075 + 0.075],
                 -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n), indexing="ij")
    a, b = i * n + j, i * n + (j + 1) % n
    c, d = (i + 1) * n + j, (i + 1) * n + (j + 1) % n
    F = [np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)]
    top, bot = len(V), len(V) + 1
    V = np.concatenate([V, [[0, 0, 0.15], [0, 0, 0.0]]])
    k = np.arange(n)
    F += [np.stack([np.full(n, top), k, (k + 1) % n], -1),
          np.stack([np.full(n, bot), (n - 1) * n + (k + 1) % n, (n - 1) * n + k], -1)]
    return V, np.concatenate(F)


def request(mesh_path: str, seconds: float) -> GraspRequest:
    T = int(round(seconds * 15))
    M = np.tile(np.eye(4), (T, 1, 1))
    lift = np.clip(np.arange(T) - 15, 0, None) * 0.012
    M[:, 0, 3], M[:, 2, 3] = 0.45, 0.75 + np.minimum(lift, 0.3)
    return GraspRequest(fps=15.0, matrices=M, mesh_path=mesh_path, seed=0)


def responsiveness(req: GraspRequest) -> dict:
    stage, gaps, done, err = ["starting"], {}, threading.Event(), []

    def work():
        try:
            generate(req, progress=lambda f, s: stage.__setitem__(0, s))
        except BaseException as e:  # reported below
            err.append(e)
        finally:
            done.set()

    th = threading.Thread(target=work)
    t0 = last = time.perf_counter()
    th.start()
    while not done.is_set():
        time.sleep(0.01)
        now = time.perf_counter()
        gaps[stage[0]] = max(gaps.get(stage[0], 0.0), now - last)
        last = now
    th.join()
    if err:
        raise err[0]
    return {"seconds": time.perf_counter() - t0, "longest_gap_s": gaps}


def cancel_latency(req: GraspRequest, stages: list[str]) -> dict:
    out = {}
    for name in stages:
        ev, when = threading.Event(), []

        def progress(f, s, name=name, ev=ev, when=when):
            if s == name and not ev.is_set():
                ev.set()
                when.append(time.perf_counter())

        try:
            generate(req, progress=progress, cancel=ev)
            out[name] = None  # finished: the stage was the last, or never reported
        except Cancelled:
            out[name] = time.perf_counter() - when[0]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grid", type=int, default=1000, help="vertices per side of the capsule's grid")
    ap.add_argument("--seconds", type=float, default=3.0, help="length of the motion")
    args = ap.parse_args(argv)
    import trimesh

    V, F = capsule(args.grid)
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "capsule.ply")
        trimesh.Trimesh(V, F, process=False).export(path)
        print(f"object: {len(V):,} vertices, {len(F):,} triangles", flush=True)
        req = request(path, args.seconds)
        r = responsiveness(req)
        print(f"generate: {r['seconds']:.1f} s; longest gap of the main thread per stage (s): "
              + json.dumps({k: round(v, 2) for k, v in r["longest_gap_s"].items()}), flush=True)
        stages = [s for s in r["longest_gap_s"] if s not in ("starting", "done")]
        lat = cancel_latency(req, stages)
        print("cancel -> Cancelled per stage (s): "
              + json.dumps({k: (None if v is None else round(v, 2)) for k, v in lat.items()}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
