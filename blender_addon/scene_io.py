# SPDX-License-Identifier: GPL-3.0-or-later
"""Blender side of the data flow: read an animated object into plain arrays, and build the
generated character (armature + skinned mesh + action) from the core's plain result.

Reading and writing happen on the main thread; the core runs in between on plain numpy data.
Axis conventions live in one place: ``Y_UP_TO_Z_UP`` (the SMPL-X body's canonical y-up frame,
facing +z, to Blender's z-up, facing -y). The motion itself is already in the z-up world."""
from __future__ import annotations

import math

import bpy
import numpy as np

from . import compat

# SMPL-X canonical (y-up, front +z) -> Blender (z-up, front -y): a +90 degree turn about x.
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
COLLECTION = "DiffGrasp"
MARK = "diffgrasp_generated"  # custom property on everything this add-on creates
SURFACE_TYPES = frozenset({"MESH", "CURVE", "SURFACE", "META", "FONT", "CURVES"})  # read through their evaluated mesh


class SceneError(ValueError):
    """The scene cannot be used as it is; the message says what to change."""


def scene_fps(scene) -> float:
    return scene.render.fps / scene.render.fps_base


def metres_per_unit(scene) -> float:
    """Blender units -> metres (the scene's Unit Scale; 1 unless the scene works in e.g. cm)."""
    return float(scene.unit_settings.scale_length) if scene.unit_settings.system != "NONE" else 1.0


def animated_range(ob) -> tuple[int, int] | None:
    """The frame range of the object's own (or its parents') keyframes, if any."""
    lo, hi = None, None
    o = ob
    while o is not None:
        ad = o.animation_data
        if ad is not None and ad.action is not None:
            a, b = ad.action.frame_range
            lo = a if lo is None else min(lo, a)
            hi = b if hi is None else max(hi, b)
        o = o.parent
    if lo is None:
        return None
    return int(math.floor(lo)), int(math.ceil(hi))


def target_problem(ob) -> str | None:
    """Why ``ob`` cannot be the object to grasp (None: it can). The operator's poll() greys the
    button with this reason; read_object raises it."""
    if ob is None:
        return "no object chosen: select the animated object to grasp (or set it in the panel)"
    if ob.get(MARK):
        return f"'{ob.name}' is a generated character, not an object to grasp"
    if ob.type not in SURFACE_TYPES:
        kind = ob.type.lower().replace("_", " ")
        article = "an" if kind[0] in "aeiou" else "a"
        return (f"'{ob.name}' is {article} {kind}, not something with a surface: choose a mesh object "
                "(curves and text are converted through their evaluated mesh)")
    return None


def read_object(context, ob, frame_start: int, frame_end: int) -> dict:
    """The object's evaluated world pose at every frame of the range (parents, constraints and
    drivers count) and its evaluated mesh in its local frame with its (constant) scale baked in.
    Returns plain arrays: frames (T,), matrices (T, 4, 4) rigid, vertices (V, 3), faces (F, 3),
    fps. Restores the scene's current frame."""
    problem = target_problem(ob)
    if problem:
        raise SceneError(problem)
    if frame_end - frame_start < 1:
        raise SceneError(f"the frame range {frame_start}-{frame_end} is shorter than two frames")
    scene = context.scene
    keep = scene.frame_current, scene.frame_subframe
    mats = []
    try:
        for f in range(frame_start, frame_end + 1):
            scene.frame_set(f)
            dg = context.evaluated_depsgraph_get()
            M = np.array(ob.evaluated_get(dg).matrix_world, dtype=np.float64)
            mats.append(M)
        scene.frame_set(frame_start)
        dg = context.evaluated_depsgraph_get()
        ev = ob.evaluated_get(dg)
        mesh = ev.to_mesh()
        try:
            mesh.calc_loop_triangles()
            nv, nt = len(mesh.vertices), len(mesh.loop_triangles)
            verts = np.zeros(nv * 3)
            mesh.vertices.foreach_get("co", verts)
            tris = np.zeros(nt * 3, dtype=np.int64)
            mesh.loop_triangles.foreach_get("vertices", tris)
        finally:
            ev.to_mesh_clear()
    finally:
        scene.frame_set(keep[0], subframe=keep[1])
    if nt == 0:
        raise SceneError(f"'{ob.name}' has no faces: the grasp needs a closed surface (add faces or a Solidify)")
    mats = np.stack(mats)
    lin = mats[:, :3, :3]
    scale = np.linalg.norm(lin, axis=1)  # (T, 3) column norms
    det = np.linalg.det(lin)
    if np.any(det <= 0):
        raise SceneError(f"'{ob.name}' has a negative or zero scale: apply it (Ctrl+A > Scale) and flip normals if needed")
    if np.abs(scale - scale[:1]).max() > 1e-4 * max(scale.max(), 1e-9):
        raise SceneError(f"'{ob.name}' changes scale during the range: a grasped object must stay rigid")
    s = scale[0]
    R = lin / s[None, None, :]
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    shear = np.abs(np.einsum("tji,tjk->tik", lin / s[None, None, :], lin / s[None, None, :]) - np.eye(3)).max()
    if shear > 1e-3:
        raise SceneError(f"'{ob.name}' is sheared (a parent scaled non-uniformly): apply the transforms first")
    unit = metres_per_unit(scene)
    rigid = np.tile(np.eye(4), (len(mats), 1, 1))
    rigid[:, :3, :3], rigid[:, :3, 3] = R, mats[:, :3, 3] * unit
    verts = verts.reshape(-1, 3) * s * unit  # the scale baked into the local mesh, in metres
    return {"frames": np.arange(frame_start, frame_end + 1), "matrices": rigid, "vertices": verts,
            "faces": tris.reshape(-1, 3), "fps": scene_fps(scene), "name": ob.name}


# --- writing the character ---
def _bone_tails(J: np.ndarray, parents) -> np.ndarray:
    """A tail per joint: toward its (mean) child, or along its parent's direction at the ends."""
    tails = np.zeros_like(J)
    kids = {j: [k for k in range(len(parents)) if parents[k] == j] for j in range(len(parents))}
    for j in range(len(J)):
        if kids[j]:
            c = np.mean(J[kids[j]], 0)
            if np.linalg.norm(c - J[j]) < 1e-3:
                c = J[kids[j][0]]
            tails[j] = c
        else:
            p = parents[j]
            d = J[j] - J[p] if p >= 0 else np.array([0, 0, 0.1])
            n = np.linalg.norm(d)
            tails[j] = J[j] + (d / n if n > 1e-6 else np.array([0, 0, 1.0])) * min(max(n * 0.5, 0.01), 0.05)
        if np.linalg.norm(tails[j] - J[j]) < 1e-3:
            tails[j] = J[j] + np.array([0, 0, 0.02])
    return tails


def remove_generated(objects) -> None:
    """Delete objects this add-on made (with their armature/mesh data and actions)."""
    for ob in list(objects):
        if not ob.get(MARK):
            continue
        data, action = ob.data, ob.animation_data.action if ob.animation_data else None
        bpy.data.objects.remove(ob, do_unlink=True)
        if data is not None and data.users == 0:
            (bpy.data.armatures if isinstance(data, bpy.types.Armature) else bpy.data.meshes).remove(data)
        if action is not None and action.users == 0:
            bpy.data.actions.remove(action)


def build_character(context, result: dict, name: str = "DiffGrasp") -> "bpy.types.Object":
    """result (plain arrays from core_bridge.character_data): joint names, parents, rest joints
    (55, 3) and rest vertices (V, 3) in the body's canonical frame, faces, skin weights (V, 55),
    frames (T,), fps, pelvis locations (T, 3) and bone rotations (T, 55, 3, 3) in SMPL-X's local
    convention, contact (T, 2), metrics; lengths in metres, written in the scene's units (its Unit
    Scale). Returns the armature object (the mesh is its child)."""
    C = Y_UP_TO_Z_UP
    names, parents = result["joint_names"], result["parents"]
    J = result["rest_joints"] @ C.T  # metres
    V = result["rest_vertices"] @ C.T
    coll = bpy.data.collections.get(COLLECTION)
    if coll is None or not coll.get(MARK):
        coll = bpy.data.collections.new(COLLECTION)
        coll[MARK] = True
        context.scene.collection.children.link(coll)
    elif coll.name not in context.scene.collection.children:
        context.scene.collection.children.link(coll)

    vl = context.view_layer
    prev_active = vl.objects.active
    prev_mode = prev_active.mode if prev_active is not None else "OBJECT"
    made: list = []  # everything created, removed again if building fails
    try:
        rig = _build(context, result, name, coll, made, C, J, V, names, parents)
    except Exception as e:
        if vl.objects.active is not None and vl.objects.active.mode != "OBJECT":
            try:
                bpy.ops.object.mode_set(mode="OBJECT")
            except RuntimeError:
                pass
        for ob in [m for m in made if isinstance(m, bpy.types.Object)]:
            bpy.data.objects.remove(ob, do_unlink=True)
        for d in [m for m in made if not isinstance(m, bpy.types.Object)]:
            if d.users == 0:
                getattr(bpy.data, {bpy.types.Armature: "armatures", bpy.types.Mesh: "meshes",
                                   bpy.types.Action: "actions"}[type(d)]).remove(d)
        raise SceneError(f"writing the character failed, nothing was added: {e}") from e
    finally:
        if prev_active is not None and prev_active.name in vl.objects:
            vl.objects.active = prev_active
            if prev_mode != "OBJECT" and prev_active.mode == "OBJECT":
                try:  # back to the mode the user was in
                    bpy.ops.object.mode_set(mode=prev_mode)
                except (RuntimeError, TypeError):
                    pass
    return rig


def _build(context, result, name, coll, made, C, J, V, names, parents):
    arm = bpy.data.armatures.new(name)
    made.append(arm)
    rig = bpy.data.objects.new(name, arm)
    made.append(rig)
    rig[MARK] = True
    # the scene's Unit Scale goes into the bones, the mesh and the pelvis keys, the objects stay at
    # scale 1 (in a centimetre scene a 1.7 m character is 170 units tall): k maps metres to units
    k = 1.0 / metres_per_unit(context.scene)
    # bones need edit mode on the active object: built in the scene's own collection (always in the
    # view layer, even where the user excluded or hid "DiffGrasp"), then moved into "DiffGrasp"
    master = context.scene.collection
    master.objects.link(rig)
    vl = context.view_layer
    if vl.objects.active is not None and vl.objects.active.mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    vl.objects.active = rig
    bpy.ops.object.mode_set(mode="EDIT")
    tails = _bone_tails(J, parents) * k  # tail lengths are chosen in metres, then scaled
    ebones = []
    for j, n in enumerate(names):
        b = arm.edit_bones.new(n)
        b.head, b.tail = (J[j] * k).tolist(), tails[j].tolist()
        b.roll = 0.0
        if parents[j] >= 0:
            b.parent = ebones[parents[j]]
            b.use_connect = False
        ebones.append(b)
    bpy.ops.object.mode_set(mode="OBJECT")
    coll.objects.link(rig)
    master.objects.unlink(rig)
    B = np.stack([np.array(arm.bones[n].matrix_local, dtype=np.float64)[:3, :3] for n in names])  # rest orientations

    # the skinned mesh
    me = bpy.data.meshes.new(name + "_body")
    made.append(me)
    me.from_pydata((V * k).tolist(), [], result["faces"].tolist())
    me.update()
    body = bpy.data.objects.new(name + "_body", me)
    made.append(body)
    body[MARK] = True
    coll.objects.link(body)
    body.parent = rig
    W = result["weights"]
    for j, n in enumerate(names):
        vg = body.vertex_groups.new(name=n)
        ids = np.nonzero(W[:, j] > 1e-4)[0]
        for w in np.unique(np.round(W[ids, j], 4)):  # one add() per distinct weight, not per vertex
            sel = ids[np.round(W[ids, j], 4) == w]
            vg.add(sel.tolist(), float(w), "REPLACE")
    mod = body.modifiers.new("Armature", "ARMATURE")
    mod.object = rig
    for p in me.polygons:
        p.use_smooth = True

    # the action: P_j = B_j^T C R_j C^T B_j (joint 0: B_0^T R_go C^T B_0), pelvis location in its rest frame
    Rl = result["rotations"]  # (T, 55, 3, 3)
    T = Rl.shape[0]
    G = np.einsum("ij,tnjk,kl->tnil", C, Rl, C.T)
    G[:, 0] = Rl[:, 0] @ C.T
    P = np.einsum("nji,tnjk,nkl->tnil", B, G, B)
    q = _quats(P)  # (T, 55, 4) w, x, y, z with sign continuity
    loc = np.einsum("ji,tj->ti", B[0], result["pelvis"] - J[0]) * k
    frames = result["frames"].astype(np.float64)
    channels = [(f'pose.bones["{names[0]}"].location', i, loc[:, i], names[0]) for i in range(3)]
    for j, n in enumerate(names):
        pb = rig.pose.bones[n]
        pb.rotation_mode = "QUATERNION"
        channels += [(f'pose.bones["{n}"].rotation_quaternion', i, q[:, j, i], n) for i in range(4)]
    rig["contact_left"] = 0.0
    rig["contact_right"] = 0.0
    con = result["contact"].astype(np.float64)
    channels += [('["contact_left"]', 0, con[:, 0], "Contact"), ('["contact_right"]', 0, con[:, 1], "Contact")]
    action = bpy.data.actions.new(name + "_motion")
    made.append(action)
    compat.write_channels(rig, action, frames, channels, constant={'["contact_left"]', '["contact_right"]'})
    rig["diffgrasp_metrics"] = result.get("metrics_json", "{}")
    rig["diffgrasp_fps"] = float(result["fps"])
    assert T == len(frames)
    return rig


def _quats(R: np.ndarray) -> np.ndarray:
    """(T, N, 3, 3) -> (T, N, 4) w, x, y, z (mathutils' robust conversion), consecutive frames on
    the same hemisphere so interpolation never takes the long way round."""
    from mathutils import Matrix

    T, N = R.shape[:2]
    q = np.array([[tuple(Matrix(R[t, n].tolist()).to_quaternion()) for n in range(N)] for t in range(T)])
    for t in range(1, T):
        flip = np.sum(q[t] * q[t - 1], -1) < 0
        q[t][flip] *= -1
    return q
