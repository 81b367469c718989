"""The add-on's panel, settings and button state in bpy, without generating (fast): labels and
tooltips, the greyed grasp lock, the result box in words, the manual range from the scene, the
Object picker's filter, poll()'s reasons, and the dependency check (cheap and cached: no torch
import when the panel draws). Panels are never drawn in background mode, so the panel's draw()
runs on a stand-in layout that records what it is asked to show."""
import json
import subprocess
import sys
import textwrap

import pytest

from .test_addon import built_extension
from .conftest import need

SCRIPT = textwrap.dedent('''
    import importlib.util, json, math, sys, time
    from types import SimpleNamespace
    import bpy

    zip_path, out = sys.argv[-2:]
    bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    MOD = "bl_ext.user_default.diffgrasp"
    pkg, cb = sys.modules[MOD], sys.modules[MOD + ".core_bridge"]
    R = {}

    # the dependency check: find_spec only (no torch import), once per session, again on request
    calls = []
    real_find_spec = importlib.util.find_spec
    importlib.util.find_spec = lambda name, *a: (calls.append(name), real_find_spec(name, *a))[1]
    t = time.perf_counter()
    R["status"] = cb.dependency_status()
    R["first_check_s"] = time.perf_counter() - t
    R["first_check_calls"] = len(calls)
    n = len(calls)
    for _ in range(20):
        cb.dependency_status()
    R["calls_in_20_more"] = len(calls) - n

    class Layout:
        """Records prop/label/operator calls with whether they are drawn active (not greyed)."""
        def __init__(self, log, parent=None):
            self.log, self.parent, self.active, self.enabled = log, parent, True, True
        def on(self):
            return self.active and self.enabled and (self.parent is None or self.parent.on())
        def kid(self, *a, **k):
            return Layout(self.log, self)
        row = column = box = split = kid
        def prop(self, data, name, text=None, **k):
            self.log.append(["prop", name, self.on()])
        def label(self, text="", **k):
            self.log.append(["label", text, self.on()])
        def operator(self, idname, **k):
            self.log.append(["operator", idname, self.on()])
            return SimpleNamespace()
        def separator(self, **k):
            pass

    def draw():
        log = []
        pkg.DIFFGRASP_PT_panel.draw(SimpleNamespace(layout=Layout(log)), bpy.context)
        return log

    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    s = scene.diffgrasp
    R["draw_default"] = draw()
    R["torch_imported_after_draw"] = "torch" in sys.modules
    R["calls_after_draw"] = len(calls) - n
    cb.dependency_status(refresh=True)
    R["calls_after_refresh"] = len(calls) - n
    importlib.util.find_spec = real_find_spec

    # after Install Dependencies, the panel checks again (a session that began without them)
    cb._status = "PyTorch is not installed in Blender's Python: use Install Dependencies"
    R["draw_missing"] = draw()
    reports = []
    fake_op = SimpleNamespace(report=lambda kind, msg: reports.append(msg))
    R["install_done"] = sorted(pkg.DIFFGRASP_OT_install_dependencies._done(fake_op, 0, None, None))
    R["status_after_install"] = cb.dependency_status()
    R["install_reports"] = reports

    # labels and tooltips
    def rna(cls, name):
        p = cls.bl_rna.properties[name]
        items = [(i.identifier, i.name, i.description) for i in p.enum_items] if p.type == "ENUM" else []
        return {"name": p.name, "description": p.description, "items": items}
    R["settings_rna"] = {k: rna(pkg.DiffGraspSettings, k) for k in pkg.DiffGraspSettings.bl_rna.properties.keys()
                         if k != "rna_type"}
    op_rna = SimpleNamespace(bl_rna=bpy.ops.diffgrasp.generate_grasp.get_rna_type())
    R["operator_rna"] = {k: rna(op_rna, k) for k in op_rna.bl_rna.properties.keys() if k != "rna_type"}

    # the grasp lock greyed where it does not run
    def lock_state():
        return [e[2] for e in draw() if e[:2] == ["prop", "lock_grasp"]]
    R["lock_on_default"] = lock_state()
    s.guide_gs = s.guide_ho = s.guide_feet = False
    R["lock_no_guidance"] = lock_state()
    R["draw_no_guidance"] = draw()
    s.guide_feet = True
    R["lock_feet_only"] = lock_state()
    s.quality = "PAPER"
    R["lock_paper"] = lock_state()
    s.quality = "FAST"
    s.guide_gs = s.guide_ho = True

    # the manual range starts from the scene's range; the user's values are kept afterwards
    scene.frame_start, scene.frame_end = 10, 80
    s.use_scene_range = False
    R["manual_range_first"] = [s.frame_start, s.frame_end]
    R["draw_manual"] = draw()
    s.frame_start = 20
    scene.frame_end = 300
    s.use_scene_range = True
    s.use_scene_range = False
    R["manual_range_kept"] = [s.frame_start, s.frame_end]

    # the result box, in words, with the seed and a button to pin it
    metrics = {"hold_ratio": 0.974, "support_ratio": 1.0, "hand_penetration_p95_mm": 2.31,
               "in_grasp_sliding_mm_s": 12.4, "foot_skate_planted_mm_s": 8.0, "foot_skating": 0.3,
               "body_object_penetration_max_mm": 0.0, "pops": 0.0, "joint_out_of_range_pct": 1.25,
               "steps": 0.0, "lean_back_deg": 3.0, "gaze_deg": 12.0, "reach_peak_frac": float("nan"),
               "hold_longest_unheld": 2.0, "jerk": 41.0}
    s.last_metrics = json.dumps(metrics)
    s.last_seed = 7
    R["draw_result"] = draw()
    s.seed, s.pin_seed = 99, False
    R["pin_result"] = sorted(bpy.ops.diffgrasp.pin_last_seed())
    R["after_pin"] = [s.seed, s.pin_seed]

    # the Object picker lists objects with a surface, not cameras, Empties or the generated characters
    me = bpy.data.meshes.new("m")
    mesh = bpy.data.objects.new("Mug", me)
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    emp = bpy.data.objects.new("Marker", None)
    text = bpy.data.objects.new("Text", bpy.data.curves.new("Text", "FONT"))
    made = bpy.data.objects.new("DiffGrasp_Mug_body", bpy.data.meshes.new("made"))
    made["diffgrasp_generated"] = True
    for o in (mesh, cam, emp, text, made):
        scene.collection.objects.link(o)
    target = eval(pkg.DiffGraspSettings.__annotations__["target"], vars(pkg))  # as Blender reads it
    pick = target.keywords["poll"]
    R["picker"] = {o.name: bool(pick(s, o)) for o in (mesh, cam, emp, text, made)}

    # poll(): greyed with the reason; scripts (no 3D Viewport) name their object, so only a
    # running generation refuses them there
    def ui(active, target=None):
        s.target = target
        return pkg.generate_blocker(SimpleNamespace(area=SimpleNamespace(type="VIEW_3D"), scene=scene,
                                                    active_object=active))
    R["blocker"] = {"none": ui(None), "camera": ui(cam), "empty": ui(emp), "mesh": ui(mesh),
                    "made": ui(made), "target_over_camera": ui(cam, mesh)}
    s.target = None
    R["script_poll_nothing_active"] = bpy.ops.diffgrasp.generate_grasp.poll()
    pkg.DIFFGRASP_OT_generate_grasp.running = True
    R["blocker"]["running"] = ui(mesh)
    R["draw_running"] = draw()
    try:
        bpy.ops.diffgrasp.generate_grasp(object_name="Mug")
        R["running_call"] = "ran"
    except RuntimeError as e:
        R["running_call"] = str(e)
    pkg.DIFFGRASP_OT_generate_grasp.running = False
    json.dump(R, open(out, "w"), indent=1)
    print("DONE")
''')


@pytest.fixture(scope="module")
def panel(tmp_path_factory):
    need("bpy")
    tmp = tmp_path_factory.mktemp("panel")
    zip_path, env = built_extension(tmp)
    script, out = tmp / "panel.py", tmp / "panel.json"
    script.write_text(SCRIPT)
    r = subprocess.run([sys.executable, str(script), str(zip_path), str(out)], env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0 and "DONE" in r.stdout, r.stdout[-3000:] + r.stderr[-3000:]
    return json.loads(out.read_text())


def _labels(log):
    return [e[1] for e in log if e[0] == "label"]


def test_dependency_check_is_cheap_cached_and_redone_after_install(panel):
    assert panel["status"] is None
    assert not panel["torch_imported_after_draw"]  # find_spec, not import: the first draw does not freeze
    assert panel["first_check_s"] < 0.5, panel["first_check_s"]
    assert panel["first_check_calls"] >= 6  # torch, scipy, trimesh, igl, safetensors, the core
    assert panel["calls_in_20_more"] == 0 and panel["calls_after_draw"] == 0  # once per session
    assert panel["calls_after_refresh"] >= 6
    assert "Dependencies missing" in _labels(panel["draw_missing"])
    assert ["operator", "diffgrasp.install_dependencies", True] in panel["draw_missing"]
    assert panel["install_done"] == ["FINISHED"] and panel["status_after_install"] is None, panel["install_reports"]


def test_the_generation_settings_are_the_options_schemas(panel):
    """Every add-on setting of diffgrasp_core/options.py is a property of the panel's settings and
    of the operator, with the schema's label and description (defined once)."""
    from diffgrasp_core import options

    st, op = panel["settings_rna"], panel["operator_rna"]
    for name, kind, kw in options.addon_properties():
        for where in (st, op):
            assert where[name]["name"] == kw["name"] and where[name]["description"] == kw["description"], name
        if kind == "EnumProperty":
            assert st[name]["items"] == [list(i) for i in kw["items"]], name


def test_labels_and_tooltips_say_what_they_do(panel):
    st, op = panel["settings_rna"], panel["operator_rna"]
    assert st["frame_start"]["name"] != st["start_empty"]["name"]
    assert "Start" not in (st["frame_start"]["name"], st["start_empty"]["name"], op["frame_start"]["name"])
    for k in ("use_scene_range", "frame_start", "frame_end", "body", "gender", "shape", "betas", "start_empty",
              "quality", "guide_gs", "guide_ho", "guide_feet", "lock_grasp", "hand", "seed", "pin_seed", "candidates",
              "replace", "target"):
        assert len(st[k]["description"]) > 20, k
    for k in ("body", "gender", "quality", "shape", "hand"):
        assert all(d for _, _, d in st[k]["items"]), k
    for k in ("guide_gs", "guide_ho", "guide_feet", "quality", "body", "gender", "betas"):
        assert op[k]["description"], k
        assert op[k]["name"] == st[k]["name"], k  # the operator and the panel use the same words
    names = {st[k]["name"] for k in ("guide_gs", "guide_ho", "guide_feet")}
    assert not names & {"Hand-object", "Feet", "Grasp stabilisation"}, names
    everything = json.dumps(st["quality"]) + json.dumps(op["quality"])
    assert "espaced" not in everything and "50 steps" in everything


def test_lock_greyed_where_it_does_not_run(panel):
    assert panel["lock_on_default"] == [True]
    assert panel["lock_no_guidance"] == [False] and panel["lock_paper"] == [False]
    assert panel["lock_feet_only"] == [True]  # any correction on runs the lock (api._generate)
    assert any("needs a correction" in t for t in _labels(panel["draw_no_guidance"]))
    assert not any("needs a correction" in t for t in _labels(panel["draw_default"]))


def test_manual_range_starts_from_the_scene(panel):
    assert panel["manual_range_first"] == [10, 80]
    assert panel["manual_range_kept"] == [20, 80]  # set by the user: kept, not refilled
    props = [e[1] for e in panel["draw_manual"] if e[0] == "prop"]
    assert "frame_start" in props and "frame_end" in props
    assert "frame_start" not in [e[1] for e in panel["draw_default"] if e[0] == "prop"]


def test_result_box_in_words_with_the_seed(panel):
    labels = _labels(panel["draw_result"])
    end = next(i for i, t in enumerate(labels) if t.startswith(("Character:", "Select a generated character")))
    box = labels[labels.index("Last result") + 1:end]  # up to the character box below it
    assert "Held (firm grip)" in box and "97% of frames" in box
    assert "Hands into the object" in box and "2.3 mm" in box
    assert "Hands sliding on it" in box and "12 mm/s" in box
    assert "Feet skating" in box and "Seed 7" in box
    assert not any("_" in t for t in box), box  # no raw metric names
    assert len(box) <= 2 * 10 + 1  # the chosen lines, not every metric the core returns
    assert ["operator", "diffgrasp.pin_last_seed", True] in panel["draw_result"]
    assert panel["pin_result"] == ["FINISHED"] and panel["after_pin"] == [7, True]


def test_character_box_offers_reduce_keys_export_and_retarget(panel):
    """Below the result: Reduce Keys, Export and Retarget (Your Rig, Bone Map) for the active character, with what to select
    when none is (the operators' poll() greys the buttons then)."""
    log = panel["draw_default"]
    ops = [e[1] for e in log if e[0] == "operator"]
    assert "diffgrasp.reduce_keys" in ops and "diffgrasp.export_character" in ops and "diffgrasp.retarget" in ops
    props = [e[1] for e in log if e[0] == "prop"]
    assert "rig" in props and "bone_map" in props and "diffgrasp.write_bone_map" in ops
    assert "Select a generated character (its armature or body)" in _labels(log)


def test_object_picker_lists_only_what_can_be_grasped(panel):
    assert panel["picker"] == {"Mug": True, "Cam": False, "Marker": False, "Text": True, "DiffGrasp_Mug_body": False}


def test_poll_greys_generate_with_the_reason(panel):
    b = panel["blocker"]
    assert "no object chosen" in b["none"]
    assert "is a camera" in b["camera"] and "is an empty" in b["empty"]
    assert "generated character" in b["made"]
    assert b["mesh"] is None and b["target_over_camera"] is None  # the panel's Object wins over the active one
    assert "being generated" in b["running"]
    assert panel["script_poll_nothing_active"] is True  # scripts pass object_name: checked by the operator
    assert "being generated" in panel["running_call"]
    assert any("being generated" in t for t in _labels(panel["draw_running"]))
