"""Full-body contact sheet (Blender Workbench, headless, bpy from PyPI): one row per motion, frames
evenly spaced over the whole clip, each seen from the body's side (where a backward lean, a
straight arm or a level head show at once), a table under a resting object, titled with the
frame and that frame's trunk lean and gaze angle (``naturalness``).

    python benchmarks/body_sheet.py --out docs/body.png MOTION.npz:MESH[:LABEL] DATA_DIR@CLIP_ID[:LABEL] ...

A motion is a generated ``.npz`` with its object mesh, or a dataset clip as ``DATA_DIR@CLIP_ID``.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hand_sheet import _look_at, _mesh_object, _scene, write_sheet  # noqa: E402


def _load(spec: str):
    """-> (poses (T, 55, 3), trans, betas, object poses (T, 4, 4), ObjectGeometry, label)."""
    from diffgrasp_core.data.clips import Clip, read_dataset, resample_clip
    from diffgrasp_core.geometry import load_object

    parts = spec.split(":")
    if "@" in parts[0]:
        data, cid = parts[0].split("@")
        idx = read_dataset(data)
        c = resample_clip(Clip.load(idx.clips[cid]), 15.0)
        P = np.tile(np.eye(4), (c.frames, 1, 1))
        P[:, :3, :3], P[:, :3, 3] = c.obj_rot, c.obj_transl
        label = parts[1] if len(parts) > 1 else f"{cid} {c.extra.get('program', '')}"
        return c.poses, c.transl, c.betas, P, load_object(idx.object_path(c.object_id), name=c.object_id), label
    z = np.load(parts[0], allow_pickle=False)
    label = parts[2] if len(parts) > 2 else Path(parts[0]).stem
    T = len(z["poses"])
    return z["poses"].reshape(T, 55, 3), z["trans"], z["betas"], z["object_poses"].astype(np.float64), \
        load_object(parts[1]), label


def render_row(spec: str, frames_n: int, res: int, tmp: Path, k: int, at=None, view: str = "side"
               ) -> list[tuple[Path, str]]:
    import bpy

    from diffgrasp_core.api import get_body, motion_geometry
    from diffgrasp_core.body import smplx_format as fmt
    from diffgrasp_core.naturalness import _angle, global_rotations, trunk_lean

    poses, trans, betas, P, g, label = _load(spec)
    body = get_body(None, "neutral")
    T = len(poses)
    pick = np.clip(np.asarray(at, int), 0, T - 1) if at else np.linspace(0, T - 1, frames_n).round().astype(int)
    mg = motion_geometry(body, poses[pick], trans[pick], betas, g, P[pick, :3, :3], P[pick, :3, 3])
    G = global_rotations(poses[pick])
    J = fmt.JOINT_INDEX
    lean = trunk_lean(G)
    pf = G[:, 0, :, 2].copy()  # the pelvis's forward, for the camera
    pf[:, 2] = 0
    pf /= np.linalg.norm(pf, axis=-1, keepdims=True)
    centre = P[pick, :3, 3] + np.einsum("tij,j->ti", P[pick, :3, :3], g.centroid)
    gaze = _angle(G[:, J["head"], :, 2], centre - mg.joints[:, J["head"]])
    sc, cam = _scene(res)
    faces = body.faces.cpu().numpy()
    table_z = float(P[:, 2, 3].min() + (g.vertices @ P[int(np.argmin(P[:, 2, 3])), :3, :3].T)[:, 2].min())
    out = []
    for i, f in enumerate(pick):
        for ob in list(bpy.data.objects):
            if ob.type == "MESH":
                bpy.data.objects.remove(ob)
        _mesh_object("body", mg.vertices[i], faces, (0.85, 0.7, 0.6, 1))
        ov = g.vertices @ P[f, :3, :3].T + P[f, :3, 3]
        _mesh_object("object", ov, g.faces, (0.2, 0.45, 0.8, 1))
        pel = mg.joints[i, 0]
        fwd = pf[i]
        lat = np.array([-fwd[1], fwd[0], 0.0])
        if table_z > 0.2:  # a thin table top under where the object rests
            c0 = P[0, :3, 3]
            s = 0.3
            tv = np.array([c0 + a * s * fwd + b * s * lat for a in (-1, 1) for b in (-1, 1)])
            tv[:, 2] = table_z - 0.005
            _mesh_object("table", tv, [(0, 1, 3, 2)], (0.6, 0.6, 0.55, 1))
        if view in ("head", "profile"):  # the head and what it meets, from in front and to one side / the side
            head = mg.joints[i, J["head"]]
            _look_at(cam, head, head + (0.55 * fwd + 0.45 * lat if view == "head" else 0.7 * lat) + [0, 0, 0.1])
            cam.data.lens = 35
        else:
            _look_at(cam, pel + [0, 0, 0.25], pel + 2.6 * lat + 0.8 * fwd + [0, 0, 0.45])
            cam.data.lens = 40
        p = tmp / f"r{k}_{i}.png"
        sc.render.filepath = str(p)
        bpy.ops.render.render(write_still=True)
        out.append((p, (f"{label}\n" if i == 0 else "\n") + f"f{f} lean {lean[i]:+.0f} gaze {gaze[i]:.0f}"))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("motions", nargs="+", help="MOTION.npz:MESH[:LABEL] or DATA_DIR@CLIP_ID[:LABEL]")
    ap.add_argument("--out", required=True)
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--res", type=int, default=220)
    ap.add_argument("--at", default=None, help="these frames (comma-separated motion frame indices) instead")
    ap.add_argument("--view", choices=("side", "head", "profile"), default="side",
                    help="side: the whole body from its side; head: a close-up of the head from in front and "
                         "to one side; profile: the head from its side")
    args = ap.parse_args(argv)
    at = [int(f) for f in args.at.split(",")] if args.at else None
    with tempfile.TemporaryDirectory() as td:
        rows = [render_row(s, args.frames, args.res, Path(td), k, at, args.view) for k, s in enumerate(args.motions)]
        write_sheet(rows, args.out, height=1.85)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
