"""Inside bpy (from tests/test_addon.py): python blender_geometry.py ZIP OUT_JSON [MODEL].

Installs the extension, keyframes a mug-sized cylinder (rest on a table, lift, carry, put down) at
30 fps, generates with the bundled model (or MODEL), and measures in Blender itself, per frame
where the object moves or is lifted: the smallest distance from the evaluated character's hand
vertices (each hand's and both) to the evaluated object surface, and the deepest hand vertex
inside it. Then again with the left hand chosen, replacing the first character; then that
character's exports and key reduction (tests/blender_export.py)."""
import json
import os
import sys
from pathlib import Path

import bpy
import numpy as np
from mathutils import Vector
from mathutils.bvhtree import BVHTree

args = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
zip_path, out_json = args[0], args[1]
model = args[2] if len(args) > 2 else ""
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
MOD = "bl_ext.user_default.diffgrasp"
core = sys.modules[MOD + ".core_bridge"].core()
bpy.ops.wm.read_homefile(use_empty=True)
s = bpy.context.scene
s.render.fps = 30
bpy.ops.mesh.primitive_cylinder_add(radius=0.04, depth=0.11, location=(0.05, -0.5, 0.78 + 0.055))
ob = bpy.context.active_object
ob.name = "Cup"
keys = [(1, (0.05, -0.5, 0.835), 0.0), (25, (0.05, -0.5, 0.835), 0.0), (60, (0.08, -0.38, 1.1), 0.3),
        (90, (-0.05, -0.4, 1.05), -0.2), (110, (0.05, -0.5, 0.835), 0.0), (120, (0.05, -0.5, 0.835), 0.0)]
for f, loc, yaw in keys:
    ob.location = loc
    ob.rotation_euler = (0, 0, yaw)
    ob.keyframe_insert("location", frame=f)
    ob.keyframe_insert("rotation_euler", frame=f)
res = bpy.ops.diffgrasp.generate_grasp(object_name="Cup", model=model, candidates=2)
body = core.api.get_body(None, "neutral")
nl = len(body.vertex_set("left_hand"))
hands = np.concatenate([body.vertex_set("left_hand").numpy(), body.vertex_set("right_hand").numpy()])


def object_tree():
    """The cup's evaluated surface at the current frame (world), and its matrix."""
    oe = ob.evaluated_get(bpy.context.evaluated_depsgraph_get())
    me = oe.to_mesh()
    M = oe.matrix_world.copy()
    tree = BVHTree.FromPolygons([M @ v.co for v in me.vertices], [tuple(p.vertices) for p in me.polygons])
    oe.to_mesh_clear()
    return tree, M


def hand_vertices(rig):
    """The evaluated character's hand vertices at the current frame (world; left hand first)."""
    be = rig.children[0].evaluated_get(bpy.context.evaluated_depsgraph_get())
    bm = be.to_mesh()
    co = np.zeros(len(bm.vertices) * 3)
    bm.vertices.foreach_get("co", co)
    BM = np.array(be.matrix_world)
    be.to_mesh_clear()
    return co.reshape(-1, 3)[hands] @ BM[:3, :3].T + BM[:3, 3]


def measure(rig):
    rows = []
    prev = None
    for f in range(1, 121):
        s.frame_set(f)
        tree, M = object_tree()
        hv = hand_vertices(rig)
        near, deep = [1e9, 1e9], 0.0
        up = Vector((0.0, 0.0, 1.0))
        for i, p in enumerate(hv):
            loc, nrm, _, d = tree.find_nearest(Vector(p))
            if loc is None:
                continue
            inside = False
            if d < 0.05:  # inside test by ray parity (a face normal misleads near edges); farther is outside here
                origin, hits = Vector(p), 0
                while hits < 16:
                    h = tree.ray_cast(origin, up)
                    if h[0] is None:
                        break
                    hits += 1
                    origin = h[0] + up * 1e-6
                inside = hits % 2 == 1
            near[i >= nl] = min(near[i >= nl], 0.0 if inside else d)
            if inside:
                deep = max(deep, d)
        pos = np.array(M.translation)
        moving = prev is not None and np.linalg.norm(pos - prev) > 1e-4
        lifted = pos[2] > 0.835 + 0.01
        rows.append({"frame": f, "near": min(near), "near_left": near[0], "near_right": near[1], "deep": deep, "moving": bool(moving), "lifted": bool(lifted)})
        prev = pos
    return rows


def summary(rows):
    need = [r for r in rows if r["moving"] or r["lifted"]]
    return {"frames_needing_support": len(need),
            "held_share": float(np.mean([r["near"] < 0.015 for r in need])),
            "left_share": float(np.mean([r["near_left"] < 0.015 for r in need])),
            "right_share": float(np.mean([r["near_right"] < 0.015 for r in need])),
            "deepest_cm": float(max(r["deep"] for r in rows) * 100)}


rig = [o for o in bpy.data.objects if o.type == "ARMATURE"][0]
rows = measure(rig)
out = {"result": sorted(res), **summary(rows), "rows": rows, "blender": bpy.app.version_string}
# the left hand chosen, the previous character replaced (bpy as a module runs operators' execute
# only, even with INVOKE_DEFAULT: the panel's invoke, which copies the scene's settings, is not run)
res2 = bpy.ops.diffgrasp.generate_grasp(object_name="Cup", model=model, candidates=2, hand="LEFT", replace=True)
rigs = [o for o in bpy.data.objects if o.type == "ARMATURE"]
out["left"] = {"result": sorted(res2), "rigs": len(rigs), **summary(measure(rigs[0]))}
# the character's exports and key reduction (tests/blender_export.py; ends in other scenes)
sys.path.insert(0, str(Path(__file__).resolve().parent))
import blender_export  # noqa: E402

def hand_point(frame):
    """The side and world point of the source's hand vertex nearest the cup at ``frame``."""
    s.frame_set(frame)
    tree, _ = object_tree()
    hv = hand_vertices(rigs[0])
    i = int(np.argmin([tree.find_nearest(Vector(p))[3] for p in hv]))
    return ("left" if i < nl else "right"), Vector(hv[i])


need = [r["frame"] for r in measure(rigs[0]) if r["moving"] or r["lifted"]]
out["retarget"] = blender_export.retarget_checks(rigs[0].name, need, hand_point, object_tree)
out["export"] = blender_export.run_checks(rigs[0].name, "Cup", Path(out_json).resolve().parent, measure, summary)
with open(out_json, "w") as fh:
    json.dump(out, fh)
print("DONE", out["held_share"], out["deepest_cm"], out["left"], flush=True)
# bpy 4.2 as a Python module crashes while it shuts down after a glTF import (the file is written and
# read back correctly before that): leave without the module's teardown
sys.stderr.flush()
os._exit(0)
