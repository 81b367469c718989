"""Inside bpy (imported by tests/blender_geometry.py at its end): the character's exports and key
reduction, measured in Blender on a generated character.

- Export Character to FBX and glTF leaves the scene as it was; each file re-imported into an
  empty scene has one armature with one take and the same joint positions on every frame, and
  the two contact tracks with the character's contact values.
- Reduce Keys: the share of keys kept, every joint's largest error over the frames (Blender's
  own evaluation), the exact action kept, the hold still measured (``measure``), undo restoring
  the exact action, the NLA-strip variant.
- Bad uses (nothing selected that is a character, a wrong extension) refused with a reason."""
import sys
from pathlib import Path

import bpy
import numpy as np

MOD = "bl_ext.user_default.diffgrasp"


def joints(rig, frames, unit=1.0):
    s = bpy.context.scene
    out = []
    for f in frames:
        s.frame_set(int(f))
        out.append([np.array(rig.matrix_world @ pb.head) * unit for pb in rig.pose.bones])
    return np.array(out), [pb.name for pb in rig.pose.bones]


def state():
    s, vl = bpy.context.scene, bpy.context.view_layer
    return {"objects": sorted(o.name for o in bpy.data.objects), "actions": sorted(a.name for a in bpy.data.actions),
            "selected": sorted(o.name for o in vl.objects if o.select_get()),
            "active": vl.objects.active.name if vl.objects.active else None,
            "range": [s.frame_start, s.frame_end], "frame": s.frame_current}


def error(msg_fn):
    try:
        msg_fn()
        return "ran"
    except RuntimeError as e:
        return str(e).strip().splitlines()[-1]


def run_checks(rig_name: str, grasped: str, folder: Path, measure, summary) -> dict:
    export = sys.modules[MOD + ".export"]
    out = {}
    s, vl = bpy.context.scene, bpy.context.view_layer
    rig = bpy.data.objects[rig_name]
    lo, hi = (int(round(v)) for v in rig.animation_data.action.frame_range)
    frames = np.arange(lo, hi + 1)
    J0, names = joints(rig, frames)
    contact = {k: v.tolist() for k, v in export._contact_values(rig, frames).items()}
    out["contact_frames"] = {k: int(np.sum(v)) for k, v in contact.items()}

    # refusals: the grasped object is not a character; a file name without a known extension
    vl.objects.active = bpy.data.objects[grasped]
    out["refused_not_character"] = error(lambda: bpy.ops.diffgrasp.export_character(filepath=str(folder / "x.fbx")))
    vl.objects.active = rig
    try:
        export.export_character(bpy.context, rig, str(folder / "x.txt"))
        out["refused_extension"] = "ran"
    except ValueError as e:
        out["refused_extension"] = str(e)

    # exports from the body mesh selected (the operator finds its armature); the scene unchanged
    vl.objects.active = rig.children[0]
    before = state()
    for fmt, ext in (("FBX", ".fbx"), ("GLB", ".glb")):
        out[f"export_{fmt}"] = sorted(bpy.ops.diffgrasp.export_character(filepath=str(folder / f"char{ext}"),
                                                                         file_format=fmt))
    out["scene_unchanged_by_export"] = state() == before
    out["export_state"] = [before, state()]

    # reduce keys: the exact action kept, joints within the bound, the object still held; undo
    vl.objects.active = rig
    exact = rig.animation_data.action.name
    fcs = sys.modules[MOD + ".compat"].all_fcurves
    n_exact = sum(len(fc.keyframe_points) for fc in fcs(rig.animation_data.action))
    bpy.ops.ed.undo_push(message="before Reduce Keys")
    out["reduce"] = sorted(bpy.ops.diffgrasp.reduce_keys("EXEC_DEFAULT", True, max_error=5.0))  # with undo, as from the UI
    rig = bpy.data.objects[rig_name]
    act = rig.animation_data.action
    out["reduced_action"] = act.name
    out["exact_kept"] = exact in bpy.data.actions and bpy.data.actions[exact].use_fake_user
    out["keys_share"] = sum(len(fc.keyframe_points) for fc in fcs(act)) / n_exact
    out["bezier_share"] = float(np.mean([k.interpolation == "BEZIER" for fc in fcs(act) for k in fc.keyframe_points
                                         if "pose.bones" in fc.data_path]))
    J1, _ = joints(rig, frames)
    out["reduced_max_err_mm"] = float(np.linalg.norm(J1 - J0, axis=-1).max() * 1000)
    out["reduced_hold"] = summary(measure(rig))
    bpy.ops.ed.undo()
    rig, vl = bpy.data.objects[rig_name], bpy.context.view_layer  # undo replaces the data: fetch again
    out["undo_action"] = rig.animation_data.action.name
    J2, _ = joints(rig, frames)
    out["undo_max_err_mm"] = float(np.linalg.norm(J2 - J0, axis=-1).max() * 1000)
    vl.objects.active = rig
    out["reduce_nla"] = sorted(bpy.ops.diffgrasp.reduce_keys(max_error=5.0, as_nla=True))
    ad = rig.animation_data
    out["nla"] = {"action": ad.action.name if ad.action else None,
                  "strips": [[st.name, st.action.name, int(st.frame_start)] for tr in ad.nla_tracks for st in tr.strips]}
    J3, _ = joints(rig, frames)
    out["nla_max_err_mm"] = float(np.linalg.norm(J3 - J0, axis=-1).max() * 1000)

    # re-import each file into an empty scene at the same frame rate
    s = bpy.context.scene
    fps, base = s.render.fps, s.render.fps_base
    for fmt, ext in (("FBX", ".fbx"), ("GLB", ".glb")):
        bpy.ops.wm.read_homefile(use_empty=True)
        s2 = bpy.context.scene
        s2.render.fps, s2.render.fps_base = fps, base
        if fmt == "FBX":
            bpy.ops.import_scene.fbx(filepath=str(folder / f"char{ext}"), anim_offset=0.0)
        else:
            bpy.ops.import_scene.gltf(filepath=str(folder / f"char{ext}"))
        arms = [o for o in bpy.data.objects if o.type == "ARMATURE"]
        r = {"armatures": len(arms), "meshes": sorted(o.name for o in bpy.data.objects if o.type == "MESH"),
             "armature_actions": sorted({a.name for a in bpy.data.actions if a.name.startswith(rig_name + "|")}
                                        | ({arms[0].animation_data.action.name} if arms and arms[0].animation_data
                                           and arms[0].animation_data.action else set()))}
        if arms:
            J, nm = joints(arms[0], frames)
            common = [n for n in names if n in nm]
            r["bones_matched"] = len(common) == len(names)
            J = J[:, [nm.index(n) for n in common]]
            r["max_err_mm"] = float(np.linalg.norm(J - J0[:, [names.index(n) for n in common]], axis=-1).max() * 1000)
        for side in ("contact_left", "contact_right"):
            e = [o for o in bpy.data.objects if o.name.endswith(side) and o.type == "EMPTY"]
            if not e:
                r[side] = "missing"
                continue
            z = []
            for f in frames:
                bpy.context.scene.frame_set(int(f))
                z.append(e[0].matrix_local.translation.z)
            r[side] = int(np.sum(np.abs(np.array(z) - np.array(contact[side])) > 1e-3))  # frames that differ
        out[f"reimport_{fmt}"] = r
    return out
