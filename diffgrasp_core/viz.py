"""Matplotlib pictures of the body (no Blender needed): shaded orthographic mesh renders."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _shade(ax, verts: np.ndarray, faces: np.ndarray, view: np.ndarray, up: np.ndarray,
           color=(0.75, 0.62, 0.52)):
    """Draw a mesh in one colour (see ``_shade_colored``)."""
    _shade_colored(ax, verts, faces, np.tile(np.asarray(color, float), (len(faces), 1)), view, up, pad=0.02)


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


def _clip_view(global_orient0: np.ndarray):
    """(the body's horizontal forward, a view direction from its front-right and above) at frame 0."""
    fwd = global_orient0[:, 2].copy()
    fwd[2] = 0
    fwd /= np.linalg.norm(fwd) + 1e-9
    return fwd, fwd + np.cross(np.array([0, 0, 1.0]), fwd) * 0.8 + np.array([0, 0, 0.45])


def _table_mesh(clip, forward=None):
    """A table top (60 x 45 cm slab, 3 cm thick) under the object's starting pose, for pictures of
    synthetic clips (their object starts on a table whose top is the object's base)."""
    import trimesh

    if "table_h" not in clip.extra:
        return None
    top = float(clip.obj_transl[0][2])
    m = trimesh.creation.box(extents=(0.6, 0.45, 0.03))
    if forward is not None:  # the table extends away from the body, its near edge by the object
        a = float(np.arctan2(forward[1], forward[0]))
        m.apply_transform(trimesh.transformations.rotation_matrix(a + np.pi / 2, [0, 0, 1]))
        c = np.asarray(clip.obj_transl[0][:2]) + 0.16 * np.asarray(forward[:2])
    else:
        c = clip.obj_transl[0][:2]
    m.apply_translation([c[0], c[1], top - 0.015 - 0.001])
    return m


def _scene(V, faces, clip, mesh, f, table):
    """Body + object (+ table) vertices, faces and colours of frame f."""
    ov = mesh.vertices @ clip.obj_rot[f].T + clip.obj_transl[f]
    parts = [(V, faces, [0.75, 0.62, 0.52]), (ov, mesh.faces, [0.35, 0.55, 0.85])]
    if table is not None:
        parts.append((table.vertices, table.faces, [0.6, 0.6, 0.6]))
    verts, fs, cols, n = [], [], [], 0
    for v, fc, col in parts:
        verts.append(v)
        fs.append(np.asarray(fc) + n)
        cols.append(np.tile(col, (len(fc), 1)))
        n += len(v)
    return np.concatenate(verts), np.concatenate(fs), np.concatenate(cols)


def render_clip_sheet(model, clips_and_meshes, out_path: str | Path, frames_per_clip: int = 5, table=True) -> Path:
    """A contact sheet: rows = clips, columns = evenly spaced frames. ``clips_and_meshes``:
    [(Clip, trimesh.Trimesh)] in world z-up; drawn from the front-right, 3/4 view."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from .rotations import axis_angle_to_matrix

    rows = len(clips_and_meshes)
    fig, axes = plt.subplots(rows, frames_per_clip, figsize=(3.2 * frames_per_clip, 4.2 * rows), squeeze=False)
    faces = model.faces.numpy()
    for r, (clip, mesh) in enumerate(clips_and_meshes):
        idx = np.linspace(0, clip.frames - 1, frames_per_clip).round().astype(int)
        rm = axis_angle_to_matrix(torch.as_tensor(clip.poses[idx]))
        with torch.no_grad():
            V = model(rm, torch.as_tensor(clip.betas)[None].expand(len(idx), -1), torch.as_tensor(clip.transl[idx]),
                      vertices="all").vertices.numpy()
        # view from the body's front-right at frame 0
        fwd, view = _clip_view(rm[0, 0].numpy())
        tab = _table_mesh(clip, fwd) if table else None
        for c, f in enumerate(idx):
            allv, allf, cols = _scene(V[c], faces, clip, mesh, f, tab)
            _shade_colored(axes[r, c], allv, allf, cols, view, np.array([0, 0, 1.0]))
            title = f"{clip.object_id[:22]} t={f / clip.fps:.1f}s" if c == 0 else f"t={f / clip.fps:.1f}s"
            if clip.contact is not None:
                title += " " + "".join("LR"[h] if clip.contact[f, h] else "-" for h in range(2))
            axes[r, c].set_title(title, fontsize=8)
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=70, bbox_inches="tight")
    plt.close(fig)
    return out


def _shade_colored(ax, verts, faces, colors, view, up, pad: float = 0.05):
    """Draw a mesh orthographically, looking along -view (``up`` up), with painter's ordering and
    Lambert shading; ``colors`` (F, 3) per face."""
    from matplotlib.collections import PolyCollection

    view = view / np.linalg.norm(view)
    right = np.cross(up, view)
    right /= np.linalg.norm(right)
    up2 = np.cross(view, right)
    tri = verts[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    facing = n @ view > 0
    tri, n, col = tri[facing], n[facing], colors[facing]
    order = np.argsort(tri.mean(1) @ view)
    tri, n, col = tri[order], n[order], col[order]
    light = view + 0.6 * up2 + 0.4 * right
    light /= np.linalg.norm(light)
    lum = 0.25 + 0.75 * np.clip(n @ light, 0, 1)
    xy = np.stack([tri @ right, tri @ up2], -1)
    ax.add_collection(PolyCollection(xy, facecolors=np.clip(col * lum[:, None], 0, 1), edgecolors="none", antialiased=False))
    ax.set_xlim(xy[..., 0].min() - pad, xy[..., 0].max() + pad)
    ax.set_ylim(xy[..., 1].min() - pad, xy[..., 1].max() + pad)
    ax.set_aspect("equal")
    ax.axis("off")


def _turn(view: np.ndarray, degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    c, s = np.cos(a), np.sin(a)
    return np.array([c * view[0] - s * view[1], s * view[0] + c * view[1], view[2]])


def render_clip_gif(model, clip, mesh, out_path: str | Path, every: int = 2, size: float = 3.2,
                    views: tuple = (0.0,)) -> Path:
    """An animated GIF of one clip (every ``every``-th frame), the same shading as the sheets;
    ``views``: azimuths (degrees) turned from the front-right view, one panel each."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch
    from PIL import Image

    from .rotations import axis_angle_to_matrix

    idx = np.arange(0, clip.frames, every)
    rm = axis_angle_to_matrix(torch.as_tensor(clip.poses[idx]))
    with torch.no_grad():
        V = model(rm, torch.as_tensor(clip.betas)[None].expand(len(idx), -1), torch.as_tensor(clip.transl[idx]),
                  vertices="all").vertices.numpy()
    faces = model.faces.numpy()
    fwd, view = _clip_view(rm[0, 0].numpy())
    tab = _table_mesh(clip, fwd)
    frames = []
    lims = [None] * len(views)
    for c, f in enumerate(idx):
        fig, axes = plt.subplots(1, len(views), figsize=(size * len(views), size * 1.3), squeeze=False)
        allv, allf, cols = _scene(V[c], faces, clip, mesh, f, tab)
        for k, az in enumerate(views):
            ax = axes[0, k]
            _shade_colored(ax, allv, allf, cols, _turn(view, az), np.array([0, 0, 1.0]))
            if lims[k] is None:
                lims[k] = (ax.get_xlim(), ax.get_ylim())
            ax.set_xlim(*lims[k][0])
            ax.set_ylim(*lims[k][1])
        axes[0, 0].set_title(f"{clip.object_id} t={f / clip.fps:.1f}s", fontsize=7)
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=60)
        plt.close(fig)
        buf.seek(0)
        frames.append(Image.open(buf).convert("P", palette=Image.ADAPTIVE))
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(out, save_all=True, append_images=frames[1:], duration=int(1000 * every / clip.fps), loop=0)
    return out
