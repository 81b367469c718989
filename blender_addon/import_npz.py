# SPDX-License-Identifier: GPL-3.0-or-later
"""Build a .blend from a generated motion file (``diffgrasp generate`` output):

  python blender_addon/import_npz.py OUT.npz --object MESH --out scene.blend [--table]
  blender --background --python blender_addon/import_npz.py -- OUT.npz --object MESH --out scene.blend

The object (keyed on every frame from the file's object poses), the character (the add-on's own
armature writer: 55 SMPL-X bones, skinned mesh, action), a floor, optionally a table under the
object's first pose, a camera and a light. Exit status 1 with the reason on failure."""
from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path
from types import SimpleNamespace


def _addon():
    here = Path(__file__).resolve().parent
    if str(here.parent) not in sys.path:
        sys.path.insert(0, str(here.parent))
    return importlib.import_module(here.name)


def build_scene(npz: str, mesh_path: str, out: str, table: bool = False, body_dir: str | None = None) -> Path:
    import bpy
    import numpy as np

    pkg = _addon()
    scene_io, core_bridge, compat = pkg.scene_io, pkg.core_bridge, pkg.compat
    c = core_bridge.core()
    d = c.api.load_motion_npz(npz)
    missing = [k for k in ("frames", "mocap_frame_rate", "contact", "object_poses", "gender") if k not in d]
    if missing:
        raise ValueError(f"{npz} has no {', '.join(repr(k) for k in missing)}: this script imports a DiffGrasp "
                         "result (the .npz of generate or the add-on's export), with the object's poses")
    metrics = json.loads(str(d["metrics_json"])) if "metrics_json" in d else {}
    motion = SimpleNamespace(betas=d["betas"], poses=d["poses"], trans=d["trans"], frames=d["frames"],
                             fps=float(d["mocap_frame_rate"]), contact=d["contact"], metrics=metrics,
                             gender=str(d["gender"]))
    geom = c.api.load_object(mesh_path)
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    fps = motion.fps
    scene.render.fps = int(round(fps))
    scene.render.fps_base = scene.render.fps / fps
    scene.frame_start, scene.frame_end = int(motion.frames[0]), int(motion.frames[-1])
    # the object, keyed from the file's poses
    me = bpy.data.meshes.new(Path(mesh_path).stem)
    me.from_pydata(geom.vertices.tolist(), [], geom.faces.tolist())
    me.update()
    ob = bpy.data.objects.new(Path(mesh_path).stem, me)
    scene.collection.objects.link(ob)
    P = d["object_poses"].astype(np.float64)
    ob.rotation_mode = "QUATERNION"
    q = scene_io._quats(P[:, None, :3, :3])[:, 0]
    frames = motion.frames.astype(np.float64)
    ch = [("location", i, P[:, i, 3], "Object") for i in range(3)] + \
         [("rotation_quaternion", i, q[:, i], "Object") for i in range(4)]
    compat.write_channels(ob, bpy.data.actions.new(ob.name + "_motion"), frames, ch)
    mat = bpy.data.materials.new("object")
    mat.diffuse_color = (0.25, 0.45, 0.85, 1.0)
    me.materials.append(mat)
    # the character
    data = core_bridge.character_data(c, motion, body_dir, motion.gender)
    bpy.context.view_layer.objects.active = ob
    rig = scene_io.build_character(bpy.context, data, name="DiffGrasp")
    skin = bpy.data.materials.new("skin")
    skin.diffuse_color = (0.8, 0.62, 0.5, 1.0)
    rig.children[0].data.materials.append(skin)
    # floor, table, camera, light
    bpy.ops.mesh.primitive_plane_add(size=6, location=(0, 0, 0))
    if table:
        z = float(P[0, 2, 3] + (geom.vertices @ P[0, :3, :3].T)[:, 2].min())
        bpy.ops.mesh.primitive_cube_add(size=1, location=(P[0, 0, 3], P[0, 1, 3], z / 2))
        bpy.context.active_object.scale = (0.6, 0.45, z)
        bpy.context.active_object.name = "Table"
    pel = rig.pose.bones["pelvis"]
    target = np.array(rig.matrix_world @ pel.head)
    from mathutils import Vector

    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(cam)
    cam.location = Vector((target[0] + 2.2, target[1] - 2.6, 1.5))
    cam.rotation_euler = (Vector((target[0], target[1], 1.0)) - cam.location).to_track_quat("-Z", "Y").to_euler()
    scene.camera = cam
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sun.rotation_euler = (0.7, 0.0, 0.5)
    scene.collection.objects.link(sun)
    scene.frame_set(scene.frame_start)
    outp = Path(out).resolve()
    outp.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(outp))
    return outp


def main(argv=None) -> int:
    if argv is None:
        argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    ap = argparse.ArgumentParser(prog="import_npz.py", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("npz")
    ap.add_argument("--object", required=True, help="the object's mesh (as given to generate)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--table", action="store_true", help="a table under the object's first pose")
    ap.add_argument("--body-model", default=None, help="the SMPL-X folder the motion was generated with")
    a = ap.parse_args(argv)
    try:
        p = build_scene(a.npz, a.object, a.out, a.table, a.body_model)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"saved {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
