# SPDX-License-Identifier: GPL-3.0-or-later
"""Headless batch generation.

  blender --background scene.blend --python blender_addon/batch.py -- --object Mug --out result.blend \\
      [--render DIR --engine CYCLES --samples 16] [--seed 0 --candidates 1 --quality FAST --hand AUTO]
      [--reduce-keys 5 [--nla]] [--export character.fbx|.glb|.gltf] [--target-rig Armature [--bone-map map.json]]
  python blender_addon/batch.py scene.blend --object Mug --out result.blend ...   (bpy as a module)

Loads the scene (if not already loaded by blender), enables the DiffGrasp add-on (the installed
extension, else this folder), runs Generate Grasp on the object, saves the result to --out
(never over the input file) and optionally renders the frame range to PNGs. Exit status 1 on
failure, with the reason on stderr. ``--reduce-keys MM`` replaces the every-frame keys by sparse
Bezier keys within MM of every joint (the exact action kept); ``--export`` writes the character
(armature, body, contact tracks: its own animation only, one take) to FBX or glTF;
``--target-rig`` retargets the motion onto an armature of the scene (a new action on it)."""
from __future__ import annotations

import argparse
import functools
import importlib
import sys
from pathlib import Path


@functools.cache
def options():
    """diffgrasp_core/options.py (pure Python), read before the add-on is enabled: the copy in the
    extension, else the repository's (read once)."""
    import importlib.util

    here = Path(__file__).resolve().parent
    for folder in (here / "diffgrasp_core", here.parent / "diffgrasp_core"):
        if (folder / "options.py").is_file():
            spec = importlib.util.spec_from_file_location("_diffgrasp_options", folder / "options.py")
            mod = importlib.util.module_from_spec(spec)
            sys.modules[spec.name] = mod  # dataclasses look their module up
            spec.loader.exec_module(mod)
            return mod
    raise ImportError(f"diffgrasp_core/options.py not found beside {here}")


def parse(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="batch.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("blend", nargs="?", default=None, help="scene to load (bpy module use; blender loads it itself)")
    ap.add_argument("--object", required=True, help="name of the animated object to grasp")
    ap.add_argument("--out", required=True, help="where to save the resulting .blend")
    ap.add_argument("--frame-start", type=int, default=None, help="first frame (default: the object's animated range)")
    ap.add_argument("--frame-end", type=int, default=None, help="last frame (default: the object's animated range)")
    options().add_batch_flags(ap)  # the add-on's generation settings (diffgrasp_core/options.py)
    ap.add_argument("--start-empty", default="", help="an Empty pinning the body's start")
    ap.add_argument("--model", default="", help="model folder (default: the bundled model)")
    ap.add_argument("--export-npz", default="", help="also write the motion as an SMPL-X .npz")
    ap.add_argument("--reduce-keys", type=float, default=0.0, metavar="MM",
                    help="reduce the keys, every joint within MM mm on every frame (default 0: keys on every frame)")
    ap.add_argument("--nla", action="store_true", help="with --reduce-keys: place the reduced action as an NLA strip")
    ap.add_argument("--target-rig", default="", help="also key this armature of the scene with the motion (retarget)")
    ap.add_argument("--bone-map", default="", help="with --target-rig: a JSON file {SMPL-X joint: bone} over the "
                                                   "recognised names")
    ap.add_argument("--export", default="", help="also export the character to this .fbx, .glb or .gltf file")
    ap.add_argument("--render", default=None, help="render the frame range to PNGs in this folder")
    ap.add_argument("--engine", default="CYCLES", help="CYCLES, EEVEE or WORKBENCH")
    ap.add_argument("--samples", type=int, default=16, help="Cycles samples")
    ap.add_argument("--every", type=int, default=1, help="render every n-th frame")
    return ap.parse_args(argv)


def enable_addon():
    import addon_utils
    import bpy

    for mod in ("bl_ext.user_default.diffgrasp", "diffgrasp"):
        try:
            addon_utils.enable(mod, default_set=True, handle_error=lambda e: None)
        except Exception:  # noqa: BLE001 - try the next way
            pass
        if hasattr(bpy.ops.diffgrasp, "generate_grasp") and hasattr(bpy.types.Scene, "diffgrasp"):
            return
    here = Path(__file__).resolve().parent
    sys.path.insert(0, str(here.parent))
    pkg = importlib.import_module(here.name)
    pkg.register()


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    args = parse(argv)
    import bpy

    if args.blend:
        if not Path(args.blend).is_file():
            print(f"error: {args.blend} does not exist", file=sys.stderr)
            return 1
        bpy.ops.wm.open_mainfile(filepath=str(Path(args.blend).resolve()))
    out = Path(args.out).resolve()
    if bpy.data.filepath and Path(bpy.data.filepath).resolve() == out:
        print("error: --out is the input file: choose another path (the input is never overwritten)", file=sys.stderr)
        return 1
    if args.reduce_keys < 0:
        print(f"error: --reduce-keys must be 0 (off) or a positive error in mm (got {args.reduce_keys})", file=sys.stderr)
        return 1
    if args.export:
        ext = Path(args.export).suffix.lower()
        if ext not in (".fbx", ".glb", ".gltf"):
            print(f"error: --export {args.export}: the file name must end in .fbx, .glb or .gltf", file=sys.stderr)
            return 1
        if not Path(args.export).resolve().parent.is_dir():
            print(f"error: --export {args.export}: the folder {Path(args.export).resolve().parent} does not exist",
                  file=sys.stderr)
            return 1
    user_map = None
    if args.bone_map:
        if not args.target_rig:
            print("error: --bone-map needs --target-rig", file=sys.stderr)
            return 1
        try:
            user_map = Path(args.bone_map).read_text()
        except OSError as e:
            print(f"error: --bone-map {args.bone_map}: {e.strerror}", file=sys.stderr)
            return 1
    if args.target_rig and (args.target_rig not in bpy.data.objects or bpy.data.objects[args.target_rig].type != "ARMATURE"):
        print(f"error: --target-rig: no armature named {args.target_rig!r} in the scene (armatures: "
              f"{', '.join(o.name for o in bpy.data.objects if o.type == 'ARMATURE') or 'none'})", file=sys.stderr)
        return 1
    enable_addon()
    if args.object not in bpy.data.objects:
        print(f"error: no object named {args.object!r} in the scene (objects: "
              f"{', '.join(o.name for o in bpy.data.objects)[:300]})", file=sys.stderr)
        return 1
    rng = {k: v for k, v in (("frame_start", args.frame_start), ("frame_end", args.frame_end)) if v is not None}
    before = {o.as_pointer() for o in bpy.data.objects if o.get("diffgrasp_generated")}
    try:
        res = bpy.ops.diffgrasp.generate_grasp(
            object_name=args.object, **rng,
            **{name: getattr(args, name) for name, _, _ in options().addon_properties()},
            start_empty=args.start_empty, model=args.model, export_path=args.export_npz)
    except RuntimeError as e:  # the operator's ERROR report
        print(f"error: {str(e).strip().splitlines()[-1].removeprefix('Error: ')}", file=sys.stderr)
        return 1
    if "FINISHED" not in res:
        print("error: generation did not finish", file=sys.stderr)
        return 1
    new = [o for o in bpy.data.objects if o.type == "ARMATURE" and o.get("diffgrasp_generated")
           and o.as_pointer() not in before]
    bpy.context.view_layer.objects.active = new[0]
    try:
        if args.target_rig:
            text = ""
            if user_map is not None:
                t = bpy.data.texts.new("diffgrasp bone map")
                t.write(user_map)
                text = t.name
            bpy.ops.diffgrasp.retarget(rig_name=args.target_rig, bone_map_text=text)
            print(f"retargeted onto {args.target_rig}")
        if args.reduce_keys > 0:
            bpy.ops.diffgrasp.reduce_keys(max_error=args.reduce_keys, as_nla=args.nla)
            print(f"keys reduced: joints within {args.reduce_keys:g} mm")
    except RuntimeError as e:
        print(f"error: {str(e).strip().splitlines()[-1].removeprefix('Error: ')}", file=sys.stderr)
        return 1
    out.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(out), copy=True)
    print(f"saved {out}")
    if args.export:
        fmt = {".fbx": "FBX", ".glb": "GLB", ".gltf": "GLTF"}[Path(args.export).suffix.lower()]
        try:
            bpy.ops.diffgrasp.export_character(filepath=str(Path(args.export).resolve()), file_format=fmt)
        except RuntimeError as e:
            print(f"error: {str(e).strip().splitlines()[-1].removeprefix('Error: ')}", file=sys.stderr)
            return 1
        print(f"exported {Path(args.export).resolve()}")
    if args.render:
        render(args, bpy, new[0])
    return 0


def _compat():
    """The enabled add-on's compat module (installed extension or this folder)."""
    for name, mod in list(sys.modules.items()):
        if name.endswith(".compat") and hasattr(mod, "eevee_engine") and hasattr(mod, "all_fcurves"):
            return mod
    raise RuntimeError("the DiffGrasp add-on is not loaded")


def render(args, bpy, rig) -> None:
    """Render the frames of the character just generated (not an older one in the file)."""
    compat = _compat()
    scene = bpy.context.scene
    eng = args.engine.upper()
    scene.render.engine = {"EEVEE": compat.eevee_engine(), "WORKBENCH": "BLENDER_WORKBENCH"}.get(eng, eng)
    if scene.render.engine == "CYCLES":
        scene.cycles.samples = args.samples
        scene.cycles.device = "CPU"
    ad = rig.animation_data  # the action, or the NLA strip --nla placed it in
    action = ad.action or next(st.action for tr in ad.nla_tracks for st in tr.strips)
    lo, hi = (int(round(v)) for v in action.frame_range)
    fr = list(range(lo, hi + 1))
    if scene.camera is None:
        add_camera(bpy, rig)
    folder = Path(args.render)
    folder.mkdir(parents=True, exist_ok=True)
    for f in fr[:: max(1, args.every)]:
        scene.frame_set(f)
        scene.render.filepath = str(folder / f"frame_{f:05d}.png")
        bpy.ops.render.render(write_still=True)
    print(f"rendered {len(fr[:: max(1, args.every)])} frames to {folder}")


def add_camera(bpy, rig):
    """A camera and a sun looking at the character from the front-right, if the scene has none."""
    import math

    from mathutils import Vector

    scene = bpy.context.scene
    cam = bpy.data.objects.new("DiffGrasp_camera", bpy.data.cameras.new("DiffGrasp_camera"))
    scene.collection.objects.link(cam)
    target = rig.matrix_world @ rig.pose.bones["spine3"].head
    cam.location = target + Vector((1.6, -2.8, 0.3))
    cam.rotation_euler = (target - cam.location).to_track_quat("-Z", "Y").to_euler()
    cam.data.lens = 35
    scene.camera = cam
    sun = bpy.data.objects.new("DiffGrasp_sun", bpy.data.lights.new("DiffGrasp_sun", "SUN"))
    sun.rotation_euler = (math.radians(40), 0, math.radians(30))
    sun.data.energy = 3.0
    scene.collection.objects.link(sun)


if __name__ == "__main__":
    sys.exit(main())
