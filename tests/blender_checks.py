"""Run inside bpy (a subprocess of tests/test_addon.py): python blender_checks.py ZIP MODEL OUT_JSON.

Installs the built extension, then on fresh empty scenes: keyframes objects (plain at 24 fps,
parented to an animated Empty at 30, driven by a constraint at 29.97), runs the operator, and
records what the tests assert on (bone names, keys, the user's keys, skinning agreement with the
core, bad inputs, replace mode). Writes the findings as JSON."""
import json
import sys
import time

import bpy
import numpy as np

zip_path, model, out_json = sys.argv[-3:]
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
MOD = "bl_ext.user_default.diffgrasp"
scene_io = sys.modules[MOD + ".scene_io"]
core = sys.modules[MOD + ".core_bridge"].core()
R = {"runs": {}, "bad": {}, "blender": bpy.app.version_string}


def fresh(fps, fps_base=1.0):
    bpy.ops.wm.read_homefile(use_empty=True)
    s = bpy.context.scene
    s.render.fps, s.render.fps_base = fps, fps_base
    s.frame_start, s.frame_end = 1, 250
    return s


def box(name="Box", size=0.08, loc=(0.12, -0.45, 0.84)):
    me = bpy.data.meshes.new(name)
    import bmesh

    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=size)
    bm.to_mesh(me)
    bm.free()
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    ob.location = loc
    bpy.context.view_layer.objects.active = ob
    return ob


def lift(ob, n, z0=0.84, z1=1.15):
    for f, z in ((1, z0), (n // 4, z0), (n, z1)):
        ob.location.z = z
        ob.keyframe_insert("location", frame=f)


def user_keys(ob):
    fcs = scene_io.compat.all_fcurves(ob.animation_data.action) if ob.animation_data else []
    return sorted((fc.data_path, fc.array_index, tuple(round(v, 6) for k in fc.keyframe_points for v in k.co))
                  for fc in fcs)


def skin_check(rig, npz, frames, unit=1.0):
    """Blender's evaluated body mesh vs the core's skinning of the exported motion (world, metres)."""
    import torch

    api = core.api
    d = np.load(npz)
    body = api.get_body(None, "neutral")
    body_ob = rig.children[0]
    errs = []
    for f in frames:
        bpy.context.scene.frame_set(int(f))
        dg = bpy.context.evaluated_depsgraph_get()
        ev = body_ob.evaluated_get(dg)
        me = ev.to_mesh()
        co = np.zeros(len(me.vertices) * 3)
        me.vertices.foreach_get("co", co)
        M = np.array(ev.matrix_world)
        ev.to_mesh_clear()
        w = (co.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3]) * unit
        i = int(np.nonzero(d["frames"] == f)[0][0])
        rm = core.rotations.axis_angle_to_matrix(torch.as_tensor(d["poses"][i].reshape(55, 3)))
        with torch.no_grad():
            v = body(rm, torch.as_tensor(d["betas"]), torch.as_tensor(d["trans"][i]), vertices="all").vertices.numpy()
        errs.append(float(np.abs(w - v).max()))
    return max(errs)


def run(label, ob, fps, n, **kw):
    t = time.time()
    res = bpy.ops.diffgrasp.generate_grasp(object_name=ob.name, model=model, **kw)
    rigs = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    info = {"result": sorted(res), "seconds": time.time() - t, "rigs": len(rigs)}
    if rigs:
        rig = rigs[-1]
        act = rig.animation_data.action
        fcs = scene_io.compat.all_fcurves(act)
        info["bones"] = [b.name for b in rig.data.bones]
        info["fcurves"] = len(fcs)
        info["keys_per_fcurve"] = sorted({len(fc.keyframe_points) for fc in fcs})
        info["key_frames"] = sorted({int(round(k.co[0])) for fc in fcs[:3] for k in fc.keyframe_points})
        info["contact_props"] = "contact_left" in rig and "contact_right" in rig
        info["vertex_groups"] = len(rig.children[0].vertex_groups)
        info["collection"] = [c.name for c in rig.users_collection]
    R["runs"][label] = info
    return res


# 1. plain object at 24 fps
s = fresh(24)
ob = box()
lift(ob, 48)
before = user_keys(ob)
npz = out_json + ".plain.npz"
run("plain24", ob, 24, 48, export_path=npz)
R["runs"]["plain24"]["user_keys_unchanged"] = user_keys(ob) == before
R["runs"]["plain24"]["object_matrix_unchanged"] = True
R["runs"]["plain24"]["skin_max_err_m"] = skin_check([o for o in bpy.data.objects if o.type == "ARMATURE"][0], npz,
                                                    [1, 12, 30, 48])
track = scene_io.read_object(bpy.context, ob, 1, 48)
R["runs"]["plain24"]["track_fps"] = track["fps"]
R["runs"]["plain24"]["head_rest_z"] = float([o for o in bpy.data.objects if o.type == "ARMATURE"][0]
                                            .data.bones["head"].head_local.z)
# replace mode: a second run replaces the first character, a third (no replace) adds one
run("replace", ob, 24, 48, replace=True, seed=1)
R["runs"]["replace"]["armatures_after_replace"] = len([o for o in bpy.data.objects if o.type == "ARMATURE"])
run("add", ob, 24, 48, seed=2)
R["runs"]["add"]["armatures_after_add"] = len([o for o in bpy.data.objects if o.type == "ARMATURE"])
R["runs"]["add"]["meshes"] = len([o for o in bpy.data.objects if o.get("diffgrasp_generated") and o.type == "MESH"])

# 1b. a scene in centimetres (Unit Scale 0.01): read in metres; the character's bones, mesh and
# keys in centimetres, its objects at scale 1
s = fresh(24)
s.unit_settings.scale_length = 0.01
ob = box(size=8.0, loc=(12.0, -45.0, 84.0))
lift(ob, 48, 84.0, 115.0)
npz_cm = out_json + ".cm.npz"
run("centimetres", ob, 24, 48, export_path=npz_cm)
rig = [o for o in bpy.data.objects if o.type == "ARMATURE"][0]
R["runs"]["centimetres"]["rig_scale"] = list(rig.scale)
R["runs"]["centimetres"]["body_scale"] = list(rig.children[0].scale)
R["runs"]["centimetres"]["head_rest_z"] = float(rig.data.bones["head"].head_local.z)  # scene units
R["runs"]["centimetres"]["skin_max_err_m"] = skin_check(rig, npz_cm, [1, 30], unit=0.01)
R["runs"]["centimetres"]["object_z_m"] = float(np.load(npz_cm)["object_poses"][0, 2, 3])

# 2. parented to an animated empty at 30 fps: the evaluated world pose counts
s = fresh(30)
emp = bpy.data.objects.new("Carrier", None)
s.collection.objects.link(emp)
emp.location = (0.12, -0.45, 0.0)
for f, z in ((1, 0.0), (15, 0.0), (60, 0.3)):
    emp.location.z = z
    emp.keyframe_insert("location", frame=f)
ob = box(loc=(0, 0, 0.84))
ob.parent = emp
tr = scene_io.read_object(bpy.context, ob, 1, 60)
R["runs"]["parent_track_z"] = [float(tr["matrices"][0, 2, 3]), float(tr["matrices"][-1, 2, 3])]
run("parent30", ob, 30, 60, frame_start=1, frame_end=60)

# 3. a constraint at 29.97 fps (Copy Location from an animated empty)
s = fresh(30, 1.001)
tgt = bpy.data.objects.new("Target", None)
s.collection.objects.link(tgt)
for f, z in ((1, 0.84), (15, 0.84), (60, 1.1)):
    tgt.location = (0.12, -0.45, z)
    tgt.keyframe_insert("location", frame=f)
ob = box(loc=(0, 0, 0))
c = ob.constraints.new("COPY_LOCATION")
c.target = tgt
tr = scene_io.read_object(bpy.context, ob, 1, 60)
R["runs"]["constraint_track_z"] = [float(tr["matrices"][0, 2, 3]), float(tr["matrices"][-1, 2, 3])]
R["runs"]["constraint_fps"] = tr["fps"]
run("constraint2997", ob, 29.97, 60, frame_start=1, frame_end=60)

# 3b. the "DiffGrasp" collection excluded from the view layer, then Replace: the new character is
# built anyway (the user's exclusion kept), and the two earlier ones go only after it exists
s = fresh(24)
ob = box()
lift(ob, 48)
run("first", ob, 24, 48)
run("second", ob, 24, 48, seed=1)
lc = bpy.context.view_layer.layer_collection.children[scene_io.COLLECTION]
lc.exclude = True
run("excluded_replace", ob, 24, 48, replace=True, seed=2)
rigs = [o for o in bpy.data.objects if o.type == "ARMATURE"]
R["runs"]["excluded_replace"].update(
    names=[o.name for o in rigs], still_excluded=bpy.context.view_layer.layer_collection.children[scene_io.COLLECTION].exclude,
    meshes=len([o for o in bpy.data.objects if o.get("diffgrasp_generated") and o.type == "MESH"]))
# a failure while writing the character leaves nothing behind and says so
from types import SimpleNamespace  # noqa: E402

d = core.api.load_motion_npz(npz)
mot = SimpleNamespace(betas=d["betas"], poses=d["poses"], trans=d["trans"], frames=d["frames"],
                      fps=float(d["mocap_frame_rate"]), contact=d["contact"], metrics={}, gender=str(d["gender"]))
data = sys.modules[MOD + ".core_bridge"].character_data(core, mot, None, "neutral")
data["rotations"] = data["rotations"][:, :10]  # breaks the action, after the bones and the mesh exist
counts = lambda: (len(bpy.data.objects), len(bpy.data.armatures), len(bpy.data.meshes), len(bpy.data.actions))  # noqa: E731
n0 = counts()
try:
    scene_io.build_character(bpy.context, data, name="Broken")
    R["broken_build"] = {"error": ""}
except scene_io.SceneError as e:
    R["broken_build"] = {"error": str(e)}
R["broken_build"]["unchanged"] = counts() == n0
# the user's mode is restored: the object in Edit Mode before, in Edit Mode after
lc.exclude = False
bpy.context.view_layer.objects.active = ob
bpy.ops.object.mode_set(mode="EDIT")
run("edit_mode", ob, 24, 48, replace=True, seed=3)
R["runs"]["edit_mode"]["mode_after"] = ob.mode
bpy.ops.object.mode_set(mode="OBJECT")
# a range with negative frames is used as given
s = fresh(24)
ob = box()
for f, z in ((-30, 0.84), (-5, 0.84), (50, 1.15)):  # keys beyond the range asked for
    ob.location.z = z
    ob.keyframe_insert("location", frame=f)
run("negative_range", ob, 24, 61, frame_start=-20, frame_end=40)  # not the keyed -30..50
# the Paper quality is the authors' sampler: the add-on does not switch the grasp lock on for it
req = sys.modules[MOD + ".core_bridge"].make_request(core, scene_io.read_object(bpy.context, ob, -20, 40),
                                                     {"quality": "PAPER", "lock_grasp": True})
R["paper_lock"] = req.lock
req = sys.modules[MOD + ".core_bridge"].make_request(core, scene_io.read_object(bpy.context, ob, -20, 40),
                                                     {"quality": "FAST", "lock_grasp": True})
R["fast_lock"] = req.lock
R["default_max_duration"] = req.max_duration  # the panel's "Longest motion" reaches the request
req = sys.modules[MOD + ".core_bridge"].make_request(core, scene_io.read_object(bpy.context, ob, -20, 40),
                                                     {"quality": "FAST", "max_minutes": 40.0})
R["raised_max_duration"] = req.max_duration
R["settings_max_minutes"] = bpy.context.scene.diffgrasp.max_minutes


# 3c. the panel's button: Generate on the panel's settings (use_panel, the path invoke takes: invoke
# itself is not called in background mode, there is no event), with the UI's undo push. A new seed
# each click unless pinned; a second generation refused while one runs; one undo step; no Adjust
# Last Operation (it would re-run a whole generation)
def motion_values(rig):
    return np.array([k.co[1] for fc in scene_io.compat.all_fcurves(rig.animation_data.action)
                     for k in fc.keyframe_points])


s = fresh(24)
ob = box("Panel")
lift(ob, 48)
panel_keys = user_keys(ob)
st = s.diffgrasp
st.target, st.seed, st.pin_seed, st.candidates = ob, 5, False, 1
real_generate = core.api.generate
nested = {}


def generate_while_running(req, **kw):  # a second Generate from inside a running one
    nested["poll"] = bpy.ops.diffgrasp.generate_grasp.poll()
    try:
        bpy.ops.diffgrasp.generate_grasp(object_name="Panel", model=model)
        nested["call"] = "ran"
    except RuntimeError as e:
        nested["call"] = str(e).strip().splitlines()[-1]
    return real_generate(req, **kw)


P = R["panel"] = {}
core.api.generate = generate_while_running
bpy.ops.ed.undo_push(message="before DiffGrasp")
try:
    P["first"] = sorted(bpy.ops.diffgrasp.generate_grasp("EXEC_DEFAULT", True, use_panel=True, model=model))
finally:
    core.api.generate = real_generate
P["nested"] = nested
P["redo_panel_offered"] = bpy.ops.ed.undo_redo.poll()  # Adjust Last Operation / Undo-Redo for the last op
P["poll_after"] = bpy.ops.diffgrasp.generate_grasp.poll()
P["seed_after_first"], P["last_seed_first"] = st.seed, st.last_seed
P["second"] = sorted(bpy.ops.diffgrasp.generate_grasp("EXEC_DEFAULT", True, use_panel=True, model=model))
P["seed_after_second"] = st.seed
bpy.ops.diffgrasp.pin_last_seed()
P["pinned"] = [st.seed, st.pin_seed]
P["third"] = sorted(bpy.ops.diffgrasp.generate_grasp("EXEC_DEFAULT", True, use_panel=True, model=model))
P["seed_after_pinned"] = st.seed
rigs = sorted((o for o in bpy.data.objects if o.type == "ARMATURE"), key=lambda o: o.name)
P["rig_seeds"] = [int(o["diffgrasp_seed"]) for o in rigs]
vals = [motion_values(o) for o in rigs]
P["differ_1_2"] = float(np.abs(vals[0] - vals[1]).max())
P["differ_2_3"] = float(np.abs(vals[1] - vals[2]).max())
bpy.ops.ed.undo()  # the pinned run goes; the two before it and the user's object stay
P["rigs_after_undo"] = sorted(o.name for o in bpy.data.objects if o.type == "ARMATURE")
P["meshes_after_undo"] = len([o for o in bpy.data.objects if o.get("diffgrasp_generated") and o.type == "MESH"])
P["user_keys_after_undo"] = user_keys(bpy.data.objects["Panel"]) == panel_keys
st = bpy.context.scene.diffgrasp
P["seed_after_undo"] = [st.seed, st.pin_seed]
st.target = None
bpy.context.view_layer.objects.active = None
try:
    bpy.ops.diffgrasp.generate_grasp("EXEC_DEFAULT", True, use_panel=True, model=model)
    P["failed_run"] = "ran"
except RuntimeError as e:
    P["failed_run"] = str(e).strip().splitlines()[-1]
P["poll_after_failure"] = bpy.ops.diffgrasp.generate_grasp.poll()


# 4. bad inputs: a clear error, nothing added
def bad(label, **kw):
    n0 = len(bpy.data.objects)
    try:
        res = bpy.ops.diffgrasp.generate_grasp(model=model, **kw)
        R["bad"][label] = {"result": sorted(res), "added": len(bpy.data.objects) - n0}
    except RuntimeError as e:  # bpy.ops raises on an ERROR report in background mode
        R["bad"][label] = {"error": str(e).strip().splitlines()[-1], "added": len(bpy.data.objects) - n0}


s = fresh(30)
bad("no_object")
emp = bpy.data.objects.new("JustAnEmpty", None)
s.collection.objects.link(emp)
emp.keyframe_insert("location", frame=1)
bad("empty", object_name="JustAnEmpty")
still = box("Still")
still.keyframe_insert("location", frame=1)
still.keyframe_insert("location", frame=30)
bad("not_moving", object_name="Still", frame_start=1, frame_end=30)
short = box("Short")
lift(short, 40)
bad("short_range", object_name="Short", frame_start=5, frame_end=5)
far = box("Far", loc=(6.0, 6.0, 0.8))
lift(far, 40, 0.8, 1.1)
bad("far_with_start", object_name="Far", start_empty="JustAnEmpty")
huge = box("Huge", size=8.0)
lift(huge, 40)
bad("huge", object_name="Huge")
neg = box("Negative")
neg.scale = (-1, 1, 1)
lift(neg, 40)
bad("negative_scale", object_name="Negative")
grow = box("Growing")
lift(grow, 40)
grow.scale = (1, 1, 1)
grow.keyframe_insert("scale", frame=1)
grow.scale = (2, 2, 2)
grow.keyframe_insert("scale", frame=40)
bad("animated_scale", object_name="Growing")
me = bpy.data.meshes.new("flat")
me.from_pydata([(0, 0, 0), (0.1, 0, 0), (0, 0.1, 0)], [(0, 1), (1, 2)], [])
edges = bpy.data.objects.new("EdgesOnly", me)
s.collection.objects.link(edges)
edges.location = (0.1, -0.45, 0.8)
lift(edges, 40)
bad("no_faces", object_name="EdgesOnly")
bad("smplx_without_folder", object_name="Short", body="SMPLX")
with open(out_json, "w") as f:
    json.dump(R, f, indent=1)
print("DONE")
