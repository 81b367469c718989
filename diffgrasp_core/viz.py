"""Matplotlib pictures of the body (no Blender needed): shaded orthographic mesh renders."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _shade(ax, verts: np.ndarray, faces: np.ndarray, view: np.ndarray, up: np.ndarray,
           color=(0.75, 0.62, 0.52)):
    """Draw a mesh orthographically, looking along -view (canonical y-up coordinates), with
    painter's ordering and Lambert shading."""
    from matplotlib.collections import PolyCollection

    view = view / np.linalg.norm(view)
    right = np.cross(up, view)
    right /= np.linalg.norm(right)
    up2 = np.cross(view, right)
    tri = verts[faces]  # (F, 3, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    facing = n @ view > 0
    tri, n = tri[facing], n[facing]
    depth = tri.mean(1) @ view
    order = np.argsort(depth)
    tri, n = tri[order], n[order]
    light = view + 0.6 * up2 + 0.4 * right
    light /= np.linalg.norm(light)
    lum = 0.25 + 0.75 * np.clip(n @ light, 0, 1)
    cols = np.clip(np.asarray(color)[None] * lum[:, None], 0, 1)
    xy = np.stack([tri @ right, tri @ up2], -1)
    ax.add_collection(PolyCollection(xy, facecolors=cols, edgecolors="none", antialiased=False))
    ax.set_xlim(xy[..., 0].min() - 0.02, xy[..., 0].max() + 0.02)
    ax.set_ylim(xy[..., 1].min() - 0.02, xy[..., 1].max() + 0.02)
    ax.set_aspect("equal")
    ax.axis("off")


def render_body_sheet(model, out_path: str | Path, betas=None) -> Path:
    """T-pose (front, side), a reach pose and both hands in a fist, in one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from .body import poses
    from .rotations import axis_angle_to_matrix

    b = torch.zeros(model.num_betas) if betas is None else torch.as_tensor(betas, dtype=torch.float32)
    faces = model.faces.numpy()

    def posed(p):
        rm = axis_angle_to_matrix(torch.as_tensor(p, dtype=torch.float32))
        with torch.no_grad():
            return model(rm, b, vertices="all").vertices.numpy()

    up = np.array([0.0, 1.0, 0.0])
    front, side = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    three_q = np.array([0.6, 0.25, 1.0])
    t = posed(poses.zero_pose())
    r = posed(poses.reach_pose())
    f = posed(poses.fists_pose())
    fig, axes = plt.subplots(1, 5, figsize=(20, 6), gridspec_kw={"width_ratios": [2.2, 0.8, 1.4, 1, 1]})
    _shade(axes[0], t, faces, front, up)
    axes[0].set_title("T-pose (zero pose), front")
    _shade(axes[1], t, faces, side, up)
    axes[1].set_title("side")
    _shade(axes[2], r, faces, three_q, up)
    axes[2].set_title("reach pose (3/4 view)")
    hand_ids = model.vertex_set("hands").numpy()
    keep = np.all(np.isin(faces, hand_ids), 1)
    for ax, hand, title in ((axes[3], "left_hand", "left fist"), (axes[4], "right_hand", "right fist")):
        ids = model.vertex_set(hand).numpy()
        k = np.all(np.isin(faces, ids), 1) & keep
        _shade(ax, f, faces[k], np.array([0.0, -0.8, 1.0]), up)
        ax.set_title(title + " (from below, front)")
    fig.suptitle("diffgrasp free SMPL-X-format body (from anny's CC0 MakeHuman mesh)")
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80, bbox_inches="tight")
    plt.close(fig)
    return out
