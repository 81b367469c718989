"""Model-side costs on the machine it runs on: parameter counts, denoiser forward (batch 1/16, fp32/bf16),
training steps (batch 32/64, both presets, real losses on fixture data), BPS and SDF for a
30-frame clip with a 10k-vertex object, SDF grid precompute.
Usage: .venv/bin/python benchmarks/bench_model.py [--quick]"""
import argparse
import tempfile
import time

import numpy as np
import torch
import trimesh


def timeit(fn, repeat=5, warmup=1):
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return sorted(ts)[len(ts) // 2] * 1000


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(2)
    from diffgrasp_core.network import DiffGraspNet, NetworkConfig
    from diffgrasp_core.representation import MOTION_DIM

    print("## Parameters")
    for name in ("paper", "small"):
        print(f"- {name}: {DiffGraspNet(NetworkConfig.preset(name)).num_parameters() / 1e6:.2f} M")

    print("\n## Denoiser step (encoder run once, then one decoder pass), ms")
    print("| preset | batch | fp32 | bf16 (model.bfloat16()) |\n| --- | --- | --- | --- |")
    for name in ("paper", "small"):
        for B in (1, 16):
            row = []
            for dt in (torch.float32, torch.bfloat16):
                net = DiffGraspNet(NetworkConfig.preset(name)).eval().to(dt)
                cond = (torch.randn(B, 30, 12, dtype=dt), torch.randn(B, 30, 1024, 3, dtype=dt), torch.randn(B, 13, dtype=dt))
                x = torch.randn(B, 30, MOTION_DIM, dtype=dt)
                n = torch.full((B,), 500)
                with torch.no_grad():
                    mem = net.encode(*cond)
                    row.append(timeit(lambda: net.denoise(x, n, mem), repeat=5 if args.quick else 20))
            print(f"| {name} | {B} | {row[0]:.1f} | {row[1]:.1f} |")

    print("\n## Training step (forward + backward + Adam, real losses, bf16 autocast), s")
    from diffgrasp_core.body.model import load_body_model
    from diffgrasp_core.data.dataset import WindowDataset
    from diffgrasp_core.data.fixture import write_fixture_dataset
    from diffgrasp_core.losses import LossConfig, diffgrasp_losses
    from diffgrasp_core.scheduler import DDPMScheduler
    from diffgrasp_core.train import compute_stats

    tmp = tempfile.mkdtemp()
    write_fixture_dataset(tmp, n_clips=4, frames=60)
    ds = WindowDataset(tmp, "train", stride=3, cache_dir=tmp + "/cache")
    stats = compute_stats(ds, 50, 0)
    bank = ds.sdf_bank()
    body = load_body_model()
    sched = DDPMScheduler()
    items = [ds[i % len(ds)] for i in range(64)]
    print("| preset | batch | step s | data loading s/batch (BPS + FK, 1 worker) |\n| --- | --- | --- | --- |")
    for name in ("small", "paper"):
        for B in (32, 64):
            net = DiffGraspNet(NetworkConfig.preset(name)).train()
            opt = torch.optim.Adam(net.parameters(), 1e-4)
            batch = {k: torch.stack([it[k] for it in items[:B]]) for k in items[0]}

            def step():
                x0 = stats.norm_motion(batch["motion"])
                n = torch.randint(0, 1000, (B,))
                xn = sched.add_noise(x0, torch.randn_like(x0), n)
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    x0h = net(xn, n, stats.norm_obj(batch["obj"]), stats.norm_bps(batch["bps"]), batch["ident"])
                oi = batch["object_index"]
                ls = diffgrasp_losses(x0h.float(), x0, batch, stats, body, (bank[0][oi], bank[1][oi], bank[2][oi]), LossConfig())
                opt.zero_grad()
                ls["total"].backward()
                opt.step()

            t = timeit(step, repeat=2 if args.quick or name == "paper" else 4)
            tl = timeit(lambda: [ds[i % len(ds)] for i in range(B)], repeat=2, warmup=0)
            print(f"| {name} | {B} | {t / 1000:.2f} | {tl / 1000:.2f} |")

    print("\n## Object geometry, 10k-vertex object (icosphere, 10242 vertices), 30 frames")
    from diffgrasp_core.geometry import bps_encode, make_bps_basis, object_from_arrays
    from diffgrasp_core.rotations import axis_angle_to_matrix

    m = trimesh.creation.icosphere(5, radius=0.06)
    g = object_from_arrays(m.vertices, m.faces, "sphere")
    basis = make_bps_basis()
    R = axis_angle_to_matrix(torch.randn(30, 3)).numpy()
    tr = np.random.rand(30, 3)
    print(f"- BPS (1024 basis points, KD-tree over 4000 surface samples, 2 workers): {timeit(lambda: bps_encode(g, basis, R, tr), 10):.1f} ms")
    t = time.perf_counter()
    g.sdf_grid(64)
    print(f"- SDF grid 64^3 precompute (libigl, exact + winding number): {time.perf_counter() - t:.2f} s")
    g._sdf = None
    t = time.perf_counter()
    grid = g.sdf_grid(96)
    print(f"- SDF grid 96^3 precompute: {time.perf_counter() - t:.2f} s")
    pts = torch.randn(30, 1600, 3) * 0.05
    print(f"- grid query, 30 x 1600 points: {timeit(lambda: grid.query(pts), 10):.1f} ms forward")
    p2 = pts.clone().requires_grad_()
    print(f"- grid query forward+backward: {timeit(lambda: grid.query(p2).sum().backward(), 10):.1f} ms")
    print(f"- exact SDF, 30 x 1600 points: {timeit(lambda: g.exact_sdf(pts.numpy().reshape(-1, 3)), 3):.0f} ms")


if __name__ == "__main__":
    main()
