"""Skinning speed for one 30-frame clip: joints only, hands+soles subset, full mesh; forward and
forward+backward. Usage: .venv/bin/python benchmarks/bench_body.py [--body PATH] [--repeat N]"""
import argparse
import time

import torch

from diffgrasp_core.body.model import load_body_model
from diffgrasp_core.rotations import axis_angle_to_matrix


def bench(fn, repeat):
    fn()  # warm-up
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    ts.sort()
    return ts[len(ts) // 2] * 1000


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--body", default=None)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--repeat", type=int, default=20)
    args = ap.parse_args()
    torch.set_num_threads(2)
    t = time.perf_counter()
    body = load_body_model(args.body)
    print(f"load: {(time.perf_counter() - t) * 1000:.0f} ms, {body.num_vertices} vertices, threads {torch.get_num_threads()}")
    T = args.frames
    aa = (torch.randn(T, 55, 3) * 0.3).requires_grad_()
    betas = torch.zeros(1, 10)
    transl = torch.zeros(T, 3)
    subset = body.vertex_set("hands_soles")
    print(f"| {T} frames | vertices | forward ms | forward+backward ms |")
    print("| --- | --- | --- | --- |")
    for name, verts, n in (("joints only", None, 0), ("hands + soles", subset, len(subset)),
                           ("full mesh", "all", body.num_vertices)):
        def fwd():
            with torch.no_grad():
                body(axis_angle_to_matrix(aa), betas, transl, vertices=verts)

        def fwd_bwd():
            out = body(axis_angle_to_matrix(aa), betas, transl, vertices=verts)
            loss = out.joints.square().sum() + (out.vertices.square().sum() if out.vertices is not None else 0)
            loss.backward()
            aa.grad = None

        print(f"| {name} | {n} | {bench(fwd, args.repeat):.1f} | {bench(fwd_bwd, args.repeat):.1f} |")


if __name__ == "__main__":
    main()
