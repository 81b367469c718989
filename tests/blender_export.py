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
    out["export_after_nla"] = error(lambda: bpy.ops.diffgrasp.export_character(filepath=str(folder / "nla.glb"),
                                                                               file_format="GLB"))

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


def mixamo_rig(name="Mixamo", prefix="mixamorig:", scale=0.01, arm_len=1.1, a_pose_deg=40.0, at=(0.5, 0.3, 0.0)):
    """A Mixamo-named skeleton as its FBX files import: bones in centimetres under an object at
    scale 0.01, an A-pose (arms 40 degrees down), longer arms than the character's, rolled bones."""
    import math

    from mathutils import Vector

    arm = bpy.data.armatures.new(name)
    ob = bpy.data.objects.new(name, arm)
    bpy.context.scene.collection.objects.link(ob)
    bpy.context.view_layer.objects.active = ob
    bpy.ops.object.mode_set(mode="EDIT")
    k = 1 / scale

    def bone(n, head, tail, parent=None, roll=0.0):
        b = arm.edit_bones.new(prefix + n)
        b.head, b.tail, b.roll = Vector(head) * k, Vector(tail) * k, roll
        if parent:
            b.parent = arm.edit_bones[prefix + parent]

    bone("Hips", (0, 0, 1.0), (0, 0, 1.1))
    bone("Spine", (0, 0, 1.1), (0, 0, 1.22), "Hips")
    bone("Spine1", (0, 0, 1.22), (0, 0, 1.34), "Spine")
    bone("Spine2", (0, 0, 1.34), (0, 0, 1.48), "Spine1")
    bone("Neck", (0, 0, 1.5), (0, 0, 1.6), "Spine2")
    bone("Head", (0, 0, 1.6), (0, 0, 1.8), "Neck")
    for s, sg in (("Left", 1), ("Right", -1)):
        a = math.radians(a_pose_deg)
        sh = np.array((sg * 0.18, 0, 1.45))
        d = np.array((sg * math.cos(a), 0, -math.sin(a)))
        bone(s + "Shoulder", (sg * 0.03, 0, 1.45), tuple(sh), "Spine2")
        el, wr = sh + d * 0.30 * arm_len, sh + d * 0.57 * arm_len
        bone(s + "Arm", tuple(sh), tuple(el), s + "Shoulder", roll=0.3 * sg)
        bone(s + "ForeArm", tuple(el), tuple(wr), s + "Arm", roll=-0.2 * sg)
        bone(s + "Hand", tuple(wr), tuple(wr + d * 0.08), s + "ForeArm")
        for i, f in enumerate(("Index", "Middle", "Ring", "Pinky")):
            base, prev = wr + d * 0.09 + np.array((0, -0.03 + 0.02 * i, 0)), s + "Hand"
            for j in (1, 2, 3):
                bone(f"{s}Hand{f}{j}", tuple(base), tuple(base + d * 0.03), prev)
                prev, base = f"{s}Hand{f}{j}", base + d * 0.03
        base, prev = wr + np.array((0, -0.04, 0)) + d * 0.02, s + "Hand"
        for j in (1, 2, 3):
            step = np.array((0, -0.02, 0)) + d * 0.02
            bone(f"{s}HandThumb{j}", tuple(base), tuple(base + step), prev)
            prev, base = f"{s}HandThumb{j}", base + step
        hip = np.array((sg * 0.1, 0, 1.0))
        kn, an = hip + (0, 0, -0.48), hip + (0, 0, -0.93)
        toe = an + np.array((0, -0.12, -0.05))
        bone(s + "UpLeg", tuple(hip), tuple(kn), "Hips")
        bone(s + "Leg", tuple(kn), tuple(an), s + "UpLeg")
        bone(s + "Foot", tuple(an), tuple(toe), s + "Leg")
        bone(s + "ToeBase", tuple(toe), tuple(toe + np.array((0, -0.05, 0))), s + "Foot")
    bpy.ops.object.mode_set(mode="OBJECT")
    ob.scale, ob.location = (scale,) * 3, at
    return ob


def retarget_checks(rig_name: str, need_frames: list[int], source_hand_point, object_tree) -> dict:
    """Retarget onto a Mixamo-named rig (with an action of its own) and onto Rigify's human
    metarig (Blender's bundled Rigify add-on); per rig: a marker on its hand bone, put where the
    source's hand touches the object at the middle held frame (``source_hand_point(frame)``),
    measured against the object's surface (``object_tree()`` at the current frame) on every
    frame that needs a hand; the rig's own action unchanged."""
    import addon_utils
    from mathutils import Matrix

    out = {}
    s = bpy.context.scene
    src = bpy.data.objects[rig_name]
    rigs = {"mixamo": (mixamo_rig(), "mixamorig:RightHand", "mixamorig:LeftHand")}
    addon_utils.enable("rigify", default_set=True)
    bpy.context.view_layer.objects.active = None
    bpy.ops.object.armature_human_metarig_add()
    meta = bpy.context.active_object
    meta.location = (-1.0, 2.0, 0.0)
    rigs["metarig"] = (meta, "hand.R", "hand.L")
    own = rigs["mixamo"][0]  # the user's rig has an animation of its own: left as it was
    own.pose.bones["mixamorig:Head"].rotation_mode = "XYZ"
    own.pose.bones["mixamorig:Head"].keyframe_insert("rotation_euler", frame=1)
    own_action = own.animation_data.action.name
    fcs = sys.modules[MOD + ".compat"].all_fcurves
    own_keys = [tuple(k.co) for fc in fcs(own.animation_data.action) for k in fc.keyframe_points]
    mid = need_frames[len(need_frames) // 2]
    for label, (rig, hand_r, hand_l) in rigs.items():
        vl = bpy.context.view_layer
        vl.objects.active = src
        s.diffgrasp.rig = rig
        r = {"result": sorted(bpy.ops.diffgrasp.retarget())}
        r["action"] = rig.animation_data.action.name
        s.frame_set(mid)
        side, p = source_hand_point(mid)  # ("left"|"right", world point where that hand touches)
        marker = bpy.data.objects.new(f"{label}_marker", None)
        s.collection.objects.link(marker)
        marker.parent, marker.parent_type = rig, "BONE"
        marker.parent_bone = hand_l if side == "left" else hand_r
        s.frame_set(mid)
        vl.update()
        marker.matrix_world = Matrix.Translation(p)
        dist = []
        for f in need_frames:
            s.frame_set(f)
            tree, _ = object_tree()
            dist.append(tree.find_nearest(marker.matrix_world.translation)[3])
        r["near_share"] = float(np.mean(np.array(dist) < 0.015))
        r["dist_p95_cm"] = float(np.percentile(dist, 95) * 100)
        out[label] = r
    out["own_action_kept"] = (own_action in bpy.data.actions and bpy.data.actions[own_action].use_fake_user
                              and [tuple(k.co) for fc in fcs(bpy.data.actions[own_action]) for k in fc.keyframe_points]
                              == own_keys)
    out["own_action_replaced"] = rigs["mixamo"][0].animation_data.action.name != own_action
    # the Unreal mannequin's names are recognised too (the Mixamo rig's bones renamed)
    retarget = sys.modules[MOD + ".retarget"]
    ue = mixamo_rig(name="UE", prefix="")
    names = dict(zip(retarget.PRESETS["Mixamo"].values(), retarget.PRESETS["Unreal mannequin"].values()))
    for b in ue.data.bones:
        b.name = names.get(b.name, b.name)
    preset, found = retarget.detect_map(ue)
    out["unreal_detected"] = [preset, len(found)]
    # refusals: the character itself as the rig; a bone map naming bones the rig does not have
    s.diffgrasp.rig = None
    vl.objects.active = src
    out["refused_self"] = error(lambda: bpy.ops.diffgrasp.retarget(rig_name=src.name))
    txt = bpy.data.texts.new("bad map")
    txt.write('{"left_wrist": "NoSuchBone"}')
    out["refused_map"] = error(lambda: bpy.ops.diffgrasp.retarget(rig_name=rigs["mixamo"][0].name,
                                                                  bone_map_text=txt.name))
    return out
