"""Click-to-keys time of the add-on: python benchmarks/bench_addon.py [--model DIR]

In bpy (as a module): registers the add-on from this checkout, keyframes a mug-sized cylinder for
4 s at 30 fps (rest, lift, carry, put down), runs Generate Grasp twice (the first run includes
loading the model and building the object's distance field; the second is a warm session), and
prints the operator's wall time, the core's share and the time spent writing Blender data."""
import argparse
import json
import resource
import sys
import time
from pathlib import Path

import bpy

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
ap = argparse.ArgumentParser()
ap.add_argument("--model", default="")
a = ap.parse_args(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:])
import blender_addon  # noqa: E402

blender_addon.register()
bpy.ops.wm.read_homefile(use_empty=True)
s = bpy.context.scene
s.render.fps = 30
bpy.ops.mesh.primitive_cylinder_add(radius=0.04, depth=0.11, location=(0.05, -0.5, 0.835))
ob = bpy.context.active_object
ob.name = "Cup"
for f, loc in ((1, (0.05, -0.5, 0.835)), (20, (0.05, -0.5, 0.835)), (60, (0.1, -0.38, 1.1)), (100, (0.0, -0.45, 1.0)),
               (120, (0.05, -0.5, 0.835))):
    ob.location = loc
    ob.keyframe_insert("location", frame=f)
for run in ("cold", "warm"):
    t = time.perf_counter()
    bpy.ops.diffgrasp.generate_grasp(object_name="Cup", model=a.model, replace=True)
    wall = time.perf_counter() - t
    rig = [o for o in bpy.data.objects if o.type == "ARMATURE"][-1]
    tm = json.loads(rig["diffgrasp_timings"])
    print(f"{run}: click to keys {wall:.2f} s; core {tm['total']:.2f} s; writing Blender data {tm['blender_write']:.2f} s")
print(f"peak memory (max RSS) {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
