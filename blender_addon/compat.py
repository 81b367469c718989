# SPDX-License-Identifier: GPL-3.0-or-later
"""The Blender-version differences, in one place (4.2 LTS .. 5.0).

- Actions: 4.4 added slotted/layered actions and 5.0 removed ``Action.fcurves``; 4.2/4.3 only have
  ``Action.fcurves``. ``write_channels`` writes F-curves in bulk on either.
- Eevee's engine id: 'BLENDER_EEVEE_NEXT' on 4.2-4.5, 'BLENDER_EEVEE' again on 5.0."""
from __future__ import annotations

import bpy
import numpy as np


def eevee_engine() -> str:
    ids = {e.identifier for e in bpy.types.RenderSettings.bl_rna.properties["engine"].enum_items}
    return "BLENDER_EEVEE_NEXT" if "BLENDER_EEVEE_NEXT" in ids else "BLENDER_EEVEE"


def _fcurve_maker(ob, action):
    """A function (data_path, index, group) -> new F-curve, with the action assigned to ``ob``."""
    ad = ob.animation_data or ob.animation_data_create()
    if hasattr(action, "layers") and hasattr(action, "slots"):  # 4.4+: slotted actions
        slot = action.slots.new(id_type="OBJECT", name=ob.name)
        layer = action.layers.new("Layer")
        strip = layer.strips.new(type="KEYFRAME")
        bag = strip.channelbag(slot, ensure=True)
        ad.action = action
        ad.action_slot = slot

        def make(path, index, group):
            fc = bag.fcurves.new(path, index=index)
            grp = bag.groups.get(group) or bag.groups.new(group)
            fc.group = grp
            return fc
        return make
    ad.action = action  # 4.2/4.3

    def make(path, index, group):
        return action.fcurves.new(path, index=index, action_group=group)
    return make


def write_channels(ob, action, frames: np.ndarray, channels, constant=()) -> None:
    """Key every channel on every frame in bulk (keyframe_points.add + foreach_set).
    channels: [(data_path, index, values (T,), group name)]; paths in ``constant`` step."""
    write_keys(ob, action, [(path, index, frames, values, group, "CONSTANT" if path in constant else "LINEAR")
                            for path, index, values, group in channels])


def write_keys(ob, action, channels) -> None:
    """Key each channel on its own frames in bulk; channels: [(data_path, index, frames (K,),
    values (K,), group name, interpolation)] with interpolation 'LINEAR', 'CONSTANT' or 'BEZIER'
    (automatic clamped handles: smooth, never overshooting a key)."""
    make = _fcurve_maker(ob, action)
    for path, index, frames, values, group, interp in channels:
        fc = make(path, index, group)
        K = len(frames)
        co = np.empty(2 * K, dtype=np.float32)
        co[0::2], co[1::2] = frames, values
        fc.keyframe_points.add(K)
        fc.keyframe_points.foreach_set("co", co)
        fc.keyframe_points.foreach_set("interpolation", np.full(K, _INTERP[interp], dtype=np.int32))
        if interp == "BEZIER":
            auto = np.full(K, _HANDLE["AUTO_CLAMPED"], dtype=np.int32)
            fc.keyframe_points.foreach_set("handle_left_type", auto)
            fc.keyframe_points.foreach_set("handle_right_type", auto)
        fc.update()


_INTERP = {e.identifier: e.value for e in bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items}
_HANDLE = {e.identifier: e.value for e in bpy.types.Keyframe.bl_rna.properties["handle_left_type"].enum_items}


def all_fcurves(action) -> list:
    """Every F-curve of an action, on either API."""
    if hasattr(action, "layers"):
        out = []
        for layer in action.layers:
            for strip in layer.strips:
                for bag in strip.channelbags:
                    out.extend(bag.fcurves)
        if out or not hasattr(action, "fcurves"):
            return out
    return list(action.fcurves)
