"""Pictures of generated data for docs/: a contact sheet of several clips and a GIF of one.
Usage: .venv/bin/python benchmarks/data_pictures.py DATA_DIR [--out docs]"""
import argparse
import json
from pathlib import Path

import trimesh

from diffgrasp_core.body.model import load_body_model
from diffgrasp_core.data.clips import Clip
from diffgrasp_core.viz import render_clip_gif, render_clip_sheet


def grasp_gallery(out: Path, objects=("ycb_006_mustard_bottle", "ycb_013_apple", "ycb_025_mug", "box_small",
                                       "phone", "ycb_048_hammer"), seed: int = 0) -> Path:
    """Close-ups of synthesised grasps (right hand) on several objects, two views each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    import torch

    from diffgrasp_core.data.hand import HandGeometry, synthesize_grasp
    from diffgrasp_core.data.objects import catalogue, catalogue_mesh, grasp_mesh
    from diffgrasp_core.geometry import object_from_arrays
    from diffgrasp_core.viz import _shade_colored

    body = load_body_model()
    cat = catalogue()
    hand = HandGeometry(body, np.zeros(10), "right")
    ids = hand.ids.numpy()
    remap = -np.ones(body.num_vertices, int)
    remap[ids] = np.arange(len(ids))
    hf = body.faces.numpy()
    hf = remap[hf[np.all(np.isin(hf, ids), 1)]]
    fig, axes = plt.subplots(2, len(objects), figsize=(3.4 * len(objects), 6.4))
    rng = np.random.default_rng(seed)
    for i, oid in enumerate(objects):
        m = catalogue_mesh(oid)
        g = object_from_arrays(m.vertices, m.faces, oid)
        gm = grasp_mesh(oid)  # cavities plugged, as the generator grasps them
        ext = np.ptp(m.vertices, 0)
        kind = "top" if cat[oid].grasp == "flat" or ext[2] < 0.045 else "power"
        gr = synthesize_grasp(hand, object_from_arrays(gm.vertices, gm.faces, oid).sdf_grid(64), ext, kind,
                              np.array([0.0, 1.0, 0.0]), rng)
        if gr is None:  # shown as such: the generator rejects these scenes too
            for r in range(2):
                axes[r, i].axis("off")
            axes[0, i].set_title(f"{oid}\n{kind}: no grasp passed the checks", fontsize=8)
            continue
        hv = hand.local_aa(torch.as_tensor(gr.fingers, dtype=torch.float32)[None])[0].numpy() @ gr.R_ow.T + gr.t_ow
        V = np.concatenate([hv, m.vertices])
        F = np.concatenate([hf, m.faces + len(hv)])
        C = np.concatenate([np.tile([0.75, 0.62, 0.52], (len(hf), 1)), np.tile([0.35, 0.55, 0.85], (len(m.faces), 1))])
        for r, view in enumerate((np.array([0.3, -1.0, 0.4]), np.array([-1.0, 0.5, 0.6]))):
            _shade_colored(axes[r, i], V, F, C, view, np.array([0, 0, 1.0]), pad=0.01)
        exact = g.exact_sdf(hv)
        axes[0, i].set_title(f"{oid}\n{gr.kind}: {gr.contacts} segments touch, deepest {max(0, -exact.min()) * 1000:.1f} mm",
                             fontsize=8)
    out = Path(out)
    fig.savefig(out, dpi=70, bbox_inches="tight")
    plt.close(fig)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("--out", default="docs")
    ap.add_argument("--rows", type=int, default=8)
    a = ap.parse_args()
    root = Path(a.data)
    reg = json.loads((root / "objects.json").read_text())["objects"]
    files = sorted((root / "clips").glob("*.npz"))
    chosen, seen = [], set()
    for f in files:  # one clip per program first, then anything
        c = Clip.load(f)
        key = str(c.extra.get("program"))
        if key not in seen:
            seen.add(key)
            chosen.append(c)
        if len(chosen) == a.rows:
            break
    body = load_body_model()
    mesh = lambda c: trimesh.load(root / reg[c.object_id]["file"], process=False)  # noqa: E731
    print(render_clip_sheet(body, [(c, mesh(c)) for c in chosen], Path(a.out) / "synth_sheet.png", frames_per_clip=6))
    print(render_clip_gif(body, chosen[0], mesh(chosen[0]), Path(a.out) / "synth_clip.gif", every=3))
    print(grasp_gallery(Path(a.out) / "synth_grasps.png"))


if __name__ == "__main__":
    main()
