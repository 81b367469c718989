"""Close-up contact sheet of holding hands (Blender Workbench, headless, bpy from PyPI).

For each generated motion (.npz, as written by ``generate``) with its object mesh: a row of
close-ups of the hand(s) on the object at several frames where the object needs a hand (it moves
or is held in the air), and a full view of the body at the middle one. Each close-up is titled
with the frame, whether the hold measure calls it held and which parts touch.

    python benchmarks/hand_sheet.py --out docs/hands.png  A.npz:mesh.ply[:label] B.npz:mesh.ply ...

Several motions of one clip (before/after) side by side: give them one after another.
"""
from __future__ import annotations

import argparse
import math
import tempfile
from pathlib import Path

import numpy as np


def _look_at(cam, target, location):
    from mathutils import Vector

    cam.location = Vector(location)
    direction = Vector(target) - cam.location
    cam.rotation_euler = direction.to_track_quat("-Z", "Y").to_euler()


def _scene(res: int):
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True)
    sc = bpy.context.scene
    sc.render.engine = "BLENDER_WORKBENCH"
    sc.render.resolution_x = sc.render.resolution_y = res
    sc.render.film_transparent = False
    sh = sc.display.shading
    sh.light = "STUDIO"
    sh.color_type = "OBJECT"
    sh.show_shadows = True
    sh.show_cavity = True
    sc.world = bpy.data.worlds.new("w")
    sc.world.color = (0.9, 0.9, 0.92)
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    sc.collection.objects.link(cam)
    sc.camera = cam
    return sc, cam


def _mesh_object(name, verts, faces, color):
    import bpy

    me = bpy.data.meshes.new(name)
    me.from_pydata([tuple(v) for v in verts], [], [tuple(int(i) for i in f) for f in faces])
    me.update()
    for p in me.polygons:
        p.use_smooth = True
    ob = bpy.data.objects.new(name, me)
    ob.color = color
    bpy.context.scene.collection.objects.link(ob)
    return ob


def render_motion(npz: str, mesh_path: str, frames_n: int, res: int, tmp: Path, tag: str, at=None
                  ) -> list[tuple[Path, str]]:
    import bpy
    import torch

    from diffgrasp_core.api import get_body, motion_geometry
    from diffgrasp_core.geometry import cached_sdf, load_object
    from diffgrasp_core.metrics import exact_normals, hold_frames, need_hand_frames
    from diffgrasp_core.body.hand_parts import PART_NAMES

    z = np.load(npz, allow_pickle=False)
    body = get_body(None, str(z["gender"]))
    g = load_object(mesh_path)
    P = z["object_poses"].astype(np.float64)
    T = len(P)
    need = need_hand_frames(P[:, :3, :3], P[:, :3, 3])
    cand = np.flatnonzero(need) if need.any() else np.arange(T)
    pick = np.clip(np.asarray(at, int), 0, T - 1) if at else cand[np.linspace(0, len(cand) - 1, frames_n).round().astype(int)]
    mg = motion_geometry(body, z["poses"].reshape(T, 55, 3)[pick], z["trans"][pick], z["betas"], g,
                         P[pick, :3, :3], P[pick, :3, 3], cached_sdf(g))
    locs = [mg.to_object(mg.vertices[:, ids]) for ids in mg.hand_ids]
    hf = hold_frames(mg.hand_sdf(), locs, mg.hand_parts, mg.obj_rot, exact_normals(g))
    sc, cam = _scene(res)
    faces = body.faces.cpu().numpy()
    out = []
    for i, f in enumerate(pick):
        for ob in list(bpy.data.objects):
            if ob.type == "MESH":
                bpy.data.objects.remove(ob)
        V = mg.vertices[i]
        _mesh_object("body", V, faces, (0.85, 0.7, 0.6, 1))
        ov = g.vertices @ P[f, :3, :3].T + P[f, :3, 3]
        _mesh_object("object", ov, g.faces, (0.2, 0.45, 0.8, 1))
        c = ov.mean(0)
        # the touching hand(s): aim at the mean of their vertices near the object, else the object
        near = [mg.vertices[i][ids][mg.hand_sdf()[h][i] < 0.02] for h, ids in enumerate(mg.hand_ids)]
        near = [n for n in near if len(n)]
        target = np.concatenate(near).mean(0) if near else c
        pelvis = mg.joints[i, 0]
        side = target[:2] - pelvis[:2]
        side = side / max(np.linalg.norm(side), 1e-6)
        lateral = np.array([-side[1], side[0]])
        parts = [f"{'LR'[h]}:" + "".join(PART_NAMES[p][0] for p in range(6) if hf["touching"][i, h, p])
                 for h in (0, 1) if hf["touching"][i, h].any()]
        label = f"{tag} f{int(z['frames'][f])} {'HELD' if hf['held'][i] else 'not held'} {' '.join(parts)}"
        for view, (d, up) in enumerate(((0.32, 0.12), (-0.32, 0.12))):
            loc = target + np.r_[lateral * d + side * 0.12, up]
            _look_at(cam, target, loc)
            cam.data.lens = 50
            p = tmp / f"{tag}_{i}_{view}.png"
            sc.render.filepath = str(p)
            bpy.ops.render.render(write_still=True)
            out.append((p, label if view == 0 else ""))
        # full view
        _look_at(cam, pelvis + [0, 0, 0.2], pelvis + np.r_[lateral * 2.2 + side * 1.0, 0.6])
        cam.data.lens = 40
        p = tmp / f"{tag}_{i}_full.png"
        sc.render.filepath = str(p)
        bpy.ops.render.render(write_still=True)
        out.append((p, ""))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("motions", nargs="+", help="MOTION.npz:MESH[:LABEL]")
    ap.add_argument("--out", required=True)
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--res", type=int, default=240)
    ap.add_argument("--at", default=None, help="these frames (comma-separated motion frame indices) instead")
    args = ap.parse_args(argv)
    at = [int(f) for f in args.at.split(",")] if args.at else None
    rows = []
    with tempfile.TemporaryDirectory() as td:
        for k, spec in enumerate(args.motions):
            parts = spec.split(":")
            npz, mesh = parts[0], parts[1]
            tag = parts[2] if len(parts) > 2 else Path(npz).stem
            sub = Path(td) / f"m{k}"  # a folder per motion: two with the same label must not share files
            sub.mkdir()
            rows.append(render_motion(npz, mesh, args.frames, args.res, sub, tag, at))
        write_sheet(rows, args.out, height=1.75)
    return 0


def write_sheet(rows: list[list[tuple[Path, str]]], out: str, height: float = 1.7) -> None:
    """Rows of (image, title) as one figure (matplotlib), written to ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    cols = max(len(r) for r in rows)
    fig, axes = plt.subplots(len(rows), cols, figsize=(cols * 1.6, len(rows) * height), squeeze=False)
    for r, row in enumerate(rows):
        for c in range(cols):
            ax = axes[r][c]
            ax.axis("off")
            if c < len(row):
                p, label = row[c]
                ax.imshow(Image.open(p))
                if label:
                    ax.set_title(label, fontsize=5, loc="left")
    fig.tight_layout(pad=0.2)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=150, bbox_inches="tight")
    print(f"wrote {out}")


if __name__ == "__main__":
    raise SystemExit(main())
