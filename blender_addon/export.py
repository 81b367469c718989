# SPDX-License-Identifier: GPL-3.0-or-later
"""Export a generated character to FBX or glTF as game engines and other tools read it.

What Blender's exporters do by default and what is set here instead:
- FBX writes every action in the file as a take on every object ("All Actions"), so the grasped
  object's own action came out as a second take on the armature. Here only the character (its
  armature, skinned mesh and contact tracks) is exported, with its own action as the one take,
  baked on every frame of the action's range, unsimplified, without leaf bones.
- glTF keeps 4 skin influences per vertex by default; here all of them.
- Contact: the armature's ``contact_left`` / ``contact_right`` properties are not exported by
  either format. Two Empties, ``<rig>_contact_left`` and ``<rig>_contact_right``, children of the
  armature, carry them as node tracks every engine reads: their local Z location is 1 while that
  hand holds and 0 otherwise (stepped). They exist only during the export.

Frames: an FBX time is frame / fps, so frame 0 is time 0. Blender's own FBX importer adds its
Animation Offset (1 frame by default): import with Animation Offset 0 to keep the frame numbers.
glTF stores seconds: import into a scene with the same frame rate."""
from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np

from . import compat
from .rig_motion import motion_action
from .scene_io import MARK, SceneError

FORMATS = {".fbx": "FBX", ".glb": "GLTF", ".gltf": "GLTF"}
CONTACT_PROPS = ("contact_left", "contact_right")


def character_of(ob) -> "bpy.types.Object | None":
    """The armature of a generated character from it or its body mesh (else None)."""
    if ob is None:
        return None
    if ob.type != "ARMATURE" and ob.parent is not None and ob.parent.type == "ARMATURE":
        ob = ob.parent
    return ob if ob.type == "ARMATURE" and motion_action(ob) is not None else None


def export_problem(rig, path: str) -> str | None:
    """Why ``rig`` cannot be exported to ``path`` (None if it can)."""
    if rig is None:
        return "select the generated character (its armature or body) to export"
    suffix = Path(path).suffix.lower()
    if suffix not in FORMATS:
        return f"{path!r}: the file name must end in .fbx, .glb or .gltf (got {suffix or 'no extension'!r})"
    folder = Path(path).resolve().parent
    if not folder.is_dir():
        return f"the folder {str(folder)!r} does not exist"
    return None


def _action_range(action) -> tuple[int, int]:
    lo, hi = action.frame_range
    return int(round(lo)), int(round(hi))


def _contact_values(rig, frames: np.ndarray) -> dict[str, np.ndarray]:
    """Each contact property's value on every frame (0 where the action does not key it)."""
    out = {p: np.zeros(len(frames)) for p in CONTACT_PROPS}
    for fc in compat.all_fcurves(motion_action(rig)):
        for p in CONTACT_PROPS:
            if fc.data_path == f'["{p}"]':
                out[p] = np.array([fc.evaluate(float(f)) for f in frames])
    return out


def _contact_tracks(rig, frames: np.ndarray, made: list) -> list:
    """The two contact Empties, keyed (stepped) from the rig's contact properties."""
    empties = []
    values = _contact_values(rig, frames)
    coll = rig.users_collection[0] if rig.users_collection else bpy.context.scene.collection
    for prop in CONTACT_PROPS:
        e = bpy.data.objects.new(f"{rig.name}_{prop}", None)
        made.append(e)
        e[MARK] = True
        e["diffgrasp_track"] = prop
        coll.objects.link(e)
        e.parent = rig
        e.empty_display_size = 0.02
        action = bpy.data.actions.new(e.name)
        made.append(action)
        zeros = np.zeros(len(frames))
        compat.write_channels(e, action, frames.astype(np.float64),
                              [("location", 0, zeros, "Contact"), ("location", 1, zeros, "Contact"),
                               ("location", 2, values[prop], "Contact")], constant={"location"})
        empties.append(e)
    return empties


def export_character(context, rig, path: str) -> Path:
    """Write ``rig`` (a generated character) to ``path`` (.fbx, .glb or .gltf); the scene is left
    as it was (selection, active object, frame range, current frame). Returns the path."""
    problem = export_problem(rig, path)
    if problem:
        raise SceneError(problem)
    fmt = FORMATS[Path(path).suffix.lower()]
    scene, vl = context.scene, context.view_layer
    lo, hi = _action_range(motion_action(rig))
    frames = np.arange(lo, hi + 1)
    kept = {"selected": [o for o in vl.objects if o.select_get()], "active": vl.objects.active,
            "range": (scene.frame_start, scene.frame_end), "frame": scene.frame_current,
            "mode": vl.objects.active.mode if vl.objects.active else "OBJECT"}
    made: list = []
    try:
        if kept["mode"] != "OBJECT":
            bpy.ops.object.mode_set(mode="OBJECT")
        tracks = _contact_tracks(rig, frames, made)
        for o in kept["selected"]:
            o.select_set(False)
        parts = [rig] + [c for c in rig.children if c.type == "MESH"] + tracks
        for o in parts:
            if o.name in vl.objects:
                o.select_set(True)
        vl.objects.active = rig
        scene.frame_start, scene.frame_end = int(frames[0]), int(frames[-1])
        out = str(Path(path).resolve())
        if fmt == "FBX":
            bpy.ops.export_scene.fbx(
                filepath=out, use_selection=True, object_types={"ARMATURE", "MESH", "EMPTY"},
                bake_anim=True, bake_anim_use_all_actions=False, bake_anim_use_nla_strips=False,
                bake_anim_use_all_bones=True, bake_anim_force_startend_keying=True, bake_anim_step=1.0,
                bake_anim_simplify_factor=0.0, add_leaf_bones=False, use_custom_props=True)
        else:
            bpy.ops.export_scene.gltf(
                filepath=out, export_format="GLB" if out.lower().endswith(".glb") else "GLTF_SEPARATE",
                use_selection=True, export_animations=True, export_animation_mode="ACTIVE_ACTIONS",
                export_force_sampling=True, export_frame_range=True, export_anim_slide_to_zero=False,
                export_all_influences=True, export_extras=True)
    except RuntimeError as e:
        raise SceneError(f"exporting {rig.name!r} to {path} failed: {str(e).strip().splitlines()[-1]}") from e
    finally:
        for ob in [m for m in made if isinstance(m, bpy.types.Object)]:
            bpy.data.objects.remove(ob, do_unlink=True)
        for a in [m for m in made if isinstance(m, bpy.types.Action)]:
            if a.users == 0:
                bpy.data.actions.remove(a)
        for o in vl.objects:
            o.select_set(o in kept["selected"])
        if kept["active"] is not None and kept["active"].name in vl.objects:
            vl.objects.active = kept["active"]
            if kept["mode"] != "OBJECT":
                try:
                    bpy.ops.object.mode_set(mode=kept["mode"])
                except (RuntimeError, TypeError):
                    pass
        scene.frame_start, scene.frame_end = kept["range"]
        scene.frame_set(kept["frame"])
    return Path(path).resolve()
