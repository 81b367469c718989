"""The Blender add-on end to end in bpy (a subprocess per run, user folders in a temp dir):
install the built extension, generate on keyframed / parented / constrained objects at 24, 30
and 29.97 fps, check the character, the keys, the user's data, skinning against the core, bad
inputs and replace mode (tests/blender_checks.py does the Blender side)."""
import json
import os
import subprocess
import sys

import pytest

from diffgrasp_core.body import smplx_format as fmt

from .conftest import REPO, need


# the Blender builds the end-to-end checks run on: bpy of the test environment (Blender 5.0), and
# Blender 4.2 LTS where scripts/_env.sh set it up beside it (.venv-bpy42: bpy 4.2 first, then this
# environment's packages)
BLENDERS = {"5.0": sys.executable}
if (REPO / ".venv-bpy42" / ".diffgrasp-bpy42").exists():
    BLENDERS["4.2"] = str(REPO / ".venv-bpy42" / "bin" / "python")


def built_extension(tmp):
    """Build the extension zip under tmp; the environment for a bpy subprocess using tmp's user folders."""
    sys.path.insert(0, str(REPO))
    import build_addon

    zip_path = build_addon.main(["--out", str(tmp / "dist"), "--build-dir", str(tmp / "build")])
    return zip_path, dict(os.environ, BLENDER_USER_RESOURCES=str(tmp / "user"), TMPDIR=str(tmp))


@pytest.fixture(scope="module", params=sorted(BLENDERS))
def checks(request, tiny_model, tmp_path_factory):
    need("bpy")
    tmp = tmp_path_factory.mktemp("blender")
    zip_path, env = built_extension(tmp)
    out = tmp / "checks.json"
    r = subprocess.run([BLENDERS[request.param], str(REPO / "tests" / "blender_checks.py"), str(zip_path),
                        str(tiny_model), str(out)], env=env, capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0 and "DONE" in r.stdout, r.stdout[-3000:] + r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res.get("blender", "").startswith(request.param), res.get("blender")
    return res


def test_character_bones_keys_and_collection(checks):
    for label in ("plain24", "parent30", "constraint2997", "centimetres"):
        run = checks["runs"][label]
        assert run["result"] == ["FINISHED"], label
        assert sorted(run["bones"]) == sorted(fmt.JOINT_NAMES)
        assert run["fcurves"] == 55 * 4 + 3 + 2  # rotations, root location, two contact properties
        assert run["vertex_groups"] == 55 and run["contact_props"] and run["collection"] == ["DiffGrasp"]
    assert checks["runs"]["plain24"]["keys_per_fcurve"] == [48]
    assert checks["runs"]["plain24"]["key_frames"] == list(range(1, 49))  # a key on every frame of the range
    assert checks["runs"]["parent30"]["keys_per_fcurve"] == [60]


def test_users_data_unchanged_and_fps(checks):
    p = checks["runs"]["plain24"]
    assert p["user_keys_unchanged"] and p["track_fps"] == 24.0
    assert abs(checks["runs"]["constraint_fps"] - 30 / 1.001) < 1e-5  # fps_base counts (29.97; float32 in Blender)
    # parents and constraints: the evaluated world pose is what the core sees
    assert checks["runs"]["parent_track_z"] == pytest.approx([0.84, 1.14], abs=1e-5)
    assert checks["runs"]["constraint_track_z"] == pytest.approx([0.84, 1.10], abs=1e-5)


def test_blender_skinning_equals_the_core(checks):
    """The evaluated character mesh in Blender = the core's skinning of the exported motion: this
    catches axis, unit, rest-pose and frame mistakes."""
    assert checks["runs"]["plain24"]["skin_max_err_m"] < 1e-3
    cm = checks["runs"]["centimetres"]
    assert cm["skin_max_err_m"] < 1e-3 and cm["object_z_m"] == pytest.approx(0.84, abs=1e-4)  # read in metres


def test_centimetre_scene_character_at_scale_one(checks):
    """Unit Scale 0.01: the character's bones, mesh and keys carry the scale (its rest head bone
    100 times higher, in units, than in a metre scene), the rig and its mesh stay at object scale 1."""
    cm = checks["runs"]["centimetres"]
    assert cm["rig_scale"] == pytest.approx([1.0] * 3) and cm["body_scale"] == pytest.approx([1.0] * 3)
    metres = checks["runs"]["plain24"]["head_rest_z"]
    assert metres > 0.3 and cm["head_rest_z"] == pytest.approx(100 * metres, rel=1e-4)


def test_panel_generate_new_seed_each_click_unless_pinned(checks):
    """The button (invoke on the panel's settings): seed 5, then 6 (a different motion); Pin This
    Seed repeats 6 exactly and the seed then stays."""
    p = checks["panel"]
    assert p["first"] == p["second"] == p["third"] == ["FINISHED"], p
    assert p["last_seed_first"] == 5 and p["seed_after_first"] == 6 and p["seed_after_second"] == 7
    assert p["pinned"] == [6, True] and p["seed_after_pinned"] == 6
    assert p["rig_seeds"] == [5, 6, 6]
    assert p["differ_1_2"] > 1e-3  # a new click, a new variation
    assert p["differ_2_3"] < 1e-6  # the pinned seed repeats it


def test_one_generation_at_a_time(checks):
    """A Generate while one runs is refused by poll() with the reason; the flag clears on success
    and on failure."""
    p = checks["panel"]
    assert p["nested"]["poll"] is False and "being generated" in p["nested"]["call"], p["nested"]
    assert p["poll_after"] is True
    assert "no object chosen" in p["failed_run"] and p["poll_after_failure"] is True


def test_generation_is_one_undo_step_without_adjust_last_operation(checks):
    p = checks["panel"]
    assert p["redo_panel_offered"] is False  # no Adjust Last Operation re-running the generation
    assert p["rigs_after_undo"] == ["DiffGrasp_Panel", "DiffGrasp_Panel.001"] and p["meshes_after_undo"] == 2
    assert p["user_keys_after_undo"]
    assert p["seed_after_undo"] == [7, False]  # the settings as they were after the second run


def test_replace_and_add(checks):
    assert checks["runs"]["replace"]["armatures_after_replace"] == 1
    assert checks["runs"]["add"]["armatures_after_add"] == 2 and checks["runs"]["add"]["meshes"] == 2


def test_excluded_collection_replace_and_failed_build(checks):
    """An excluded "DiffGrasp" collection: the character is still built (the exclusion kept) and
    Replace removes the earlier ones only once it exists; a failed build leaves nothing behind."""
    r = checks["runs"]["excluded_replace"]
    assert r["result"] == ["FINISHED"] and r["names"] == ["DiffGrasp_Box"] and r["meshes"] == 1, r
    assert r["still_excluded"] is True
    b = checks["broken_build"]
    assert "writing the character failed" in b["error"] and b["unchanged"], b


def test_users_mode_negative_frames_and_paper_quality(checks):
    e = checks["runs"]["edit_mode"]
    assert e["result"] == ["FINISHED"] and e["mode_after"] == "EDIT", e
    n = checks["runs"]["negative_range"]
    assert n["result"] == ["FINISHED"] and n["key_frames"] == list(range(-20, 41)), n.get("key_frames")
    assert checks["paper_lock"] is None and checks["fast_lock"] is True  # Paper: the sampler's own (no lock)
    # the panel's "Longest motion" (minutes) is the request's limit (seconds)
    assert checks["settings_max_minutes"] == 15.0 and checks["raised_max_duration"] == 2400.0
    assert checks["default_max_duration"] is None


@pytest.mark.parametrize("label,text", [
    ("no_object", "no object chosen"), ("empty", "is an empty"), ("not_moving", "never moves"),
    ("short_range", "shorter than two frames"), ("far_with_start", "farther than any reach"),
    ("huge", "m across"), ("negative_scale", "negative or zero scale"), ("animated_scale", "changes scale"),
    ("no_faces", "has no faces"), ("smplx_without_folder", "no SMPL-X folder"),
])
def test_bad_input_reports_and_changes_nothing(checks, label, text):
    b = checks["bad"][label]
    assert text in b.get("error", "") and b["added"] == 0


def test_batch_script_end_to_end(tiny_model, tmp_path):
    """blender_addon/batch.py with bpy as a module: scene in, result .blend + a Cycles frame out."""
    need("bpy")
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"), TMPDIR=str(tmp_path))
    make = tmp_path / "make.py"
    make.write_text(
        "import bpy, sys\n"
        "bpy.ops.wm.read_homefile(use_empty=True)\n"
        "s = bpy.context.scene\n"
        "s.render.fps = 30\n"
        "s.render.resolution_x, s.render.resolution_y = 160, 120\n"
        "bpy.ops.mesh.primitive_cube_add(size=0.08, location=(0.12, -0.45, 0.84))\n"
        "ob = bpy.context.active_object\n"
        "ob.name = 'Mug'\n"
        "for f, z in ((1, 0.84), (10, 0.84), (30, 1.1)):\n"
        "    ob.location.z = z\n"
        "    ob.keyframe_insert('location', frame=f)\n"
        "bpy.ops.wm.save_as_mainfile(filepath=sys.argv[-1])\n")
    scene = tmp_path / "scene.blend"
    subprocess.run([sys.executable, str(make), str(scene)], env=env, check=True, capture_output=True, timeout=300)
    before = scene.read_bytes()
    out, frames = tmp_path / "result.blend", tmp_path / "frames"
    r = subprocess.run([sys.executable, str(REPO / "blender_addon" / "batch.py"), str(scene), "--object", "Mug",
                        "--out", str(out), "--render", str(frames), "--samples", "4", "--every", "100",
                        "--model", str(tiny_model), "--hand", "left", "--reduce-keys", "5", "--export",
                        str(tmp_path / "character.glb")], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert out.is_file() and scene.read_bytes() == before  # the input is never overwritten
    assert "keys reduced" in r.stdout and (tmp_path / "character.glb").stat().st_size > 100_000
    pngs = sorted(frames.glob("*.png"))
    assert len(pngs) == 1
    check = tmp_path / "check.py"
    check.write_text(
        "import bpy, sys, numpy as np\n"
        "img = bpy.data.images.load(sys.argv[-1])\n"
        "px = np.array(img.pixels[:]).reshape(-1, 4)\n"
        "print('LIT', float((px[:, :3].max(1) > 0.2).mean()))\n")
    r2 = subprocess.run([sys.executable, str(check), str(pngs[0])], env=env, capture_output=True, text=True, timeout=300)
    lit = float(r2.stdout.split("LIT")[-1])
    assert lit > 0.01  # the character (and object) cover part of the frame on the dark background
    # failure: a missing object -> exit 1, a reason, no output
    r3 = subprocess.run([sys.executable, str(REPO / "blender_addon" / "batch.py"), str(scene), "--object", "Nope",
                         "--out", str(tmp_path / "x.blend"), "--model", str(tiny_model)], env=env,
                        capture_output=True, text=True, timeout=300)
    assert r3.returncode == 1 and "no object named 'Nope'" in r3.stderr and not (tmp_path / "x.blend").exists()
    # a wrong export name is refused before any work
    r4 = subprocess.run([sys.executable, str(REPO / "blender_addon" / "batch.py"), str(scene), "--object", "Mug",
                         "--out", str(tmp_path / "y.blend"), "--model", str(tiny_model), "--export", "char.obj"],
                        env=env, capture_output=True, text=True, timeout=300)
    assert r4.returncode == 1 and ".fbx, .glb or .gltf" in r4.stderr and not (tmp_path / "y.blend").exists()


def test_demo_writes_npz_gif_and_blend(tiny_model, tmp_path):
    """The main job's command end to end (with the tiny model): npz, gif and a .blend whose
    character and mug are animated."""
    need("bpy")
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"), TMPDIR=str(tmp_path))
    r = subprocess.run([sys.executable, "-m", "diffgrasp_core", "demo", "--model", str(tiny_model), "--out-dir",
                        str(tmp_path / "out"), "--samples", "1"], env=env, capture_output=True, text=True, timeout=900,
                       cwd=REPO)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    for name in ("demo.npz", "demo.gif", "demo.blend"):
        assert (tmp_path / "out" / name).is_file(), name
    assert "support_ratio" in r.stdout
    check = tmp_path / "check.py"
    check.write_text(
        "import bpy, sys\n"
        "bpy.ops.wm.open_mainfile(filepath=sys.argv[-1])\n"
        "rig = [o for o in bpy.data.objects if o.type == 'ARMATURE'][0]\n"
        "mug = bpy.data.objects['mug']\n"
        "s = bpy.context.scene\n"
        "s.frame_set(s.frame_start); z0 = mug.matrix_world.translation.z; p0 = rig.pose.bones['right_wrist'].matrix.copy()\n"
        "s.frame_set((s.frame_start + s.frame_end) // 2); z1 = mug.matrix_world.translation.z\n"
        "p1 = rig.pose.bones['right_wrist'].matrix\n"
        "print('RESULT', len(rig.data.bones), round(z1 - z0, 3), (p1.translation - p0.translation).length > 0.01, s.frame_end - s.frame_start + 1)\n")
    r2 = subprocess.run([sys.executable, str(check), str(tmp_path / "out" / "demo.blend")], env=env, capture_output=True,
                        text=True, timeout=300)
    res = r2.stdout.split("RESULT")[-1].split()
    assert res[0] == "55" and float(res[1]) > 0.2 and res[2] == "True" and int(res[3]) == 196


def test_addon_enables_without_torch_and_says_so(tmp_path):
    """Blender's own Python has no torch: the add-on must still enable, name the problem and
    refuse to generate with a clear message (Install Dependencies is offered)."""
    need("bpy")
    zip_path, _ = built_extension(tmp_path)
    script = tmp_path / "notorch.py"
    script.write_text(
        "import sys\n"
        "sys.modules['torch'] = None  # import torch -> ImportError, as in a stock Blender\n"
        "import bpy\n"
        f"bpy.ops.extensions.package_install_files(filepath={str(zip_path)!r}, repo='user_default', enable_on_install=True)\n"
        "mod = 'bl_ext.user_default.diffgrasp'\n"
        "assert mod in bpy.context.preferences.addons\n"
        "status = sys.modules[mod + '.core_bridge'].dependency_status()\n"
        "print('STATUS', status)\n"
        "assert hasattr(bpy.ops.diffgrasp, 'install_dependencies')\n"
        "bpy.ops.mesh.primitive_cube_add()\n"
        "try:\n"
        "    bpy.ops.diffgrasp.generate_grasp()\n"
        "    print('NOERROR')\n"
        "except RuntimeError as e:\n"
        "    print('ERROR', str(e).strip().splitlines()[-1])\n"
        "assert not bpy.app.online_access\n"
        "try:\n"
        "    bpy.ops.diffgrasp.install_dependencies('INVOKE_DEFAULT')\n"
        "    print('INSTALLED')\n"
        "except RuntimeError as e:\n"
        "    print('INSTALLERR', str(e).strip().splitlines()[-1])\n")
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"), TMPDIR=str(tmp_path))
    r = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "STATUS PyTorch is not installed" in r.stdout and "Install Dependencies" in r.stdout
    assert "ERROR" in r.stdout and "PyTorch is not installed" in r.stdout.split("ERROR")[-1]
    # Install Dependencies (invoked as from the panel) with Blender offline: refused, saying how
    assert "INSTALLERR" in r.stdout and "offline" in r.stdout.split("INSTALLERR")[-1]


BUNDLED = REPO / "models" / "diffgrasp_small" / "config.json"


@pytest.fixture(scope="module", params=sorted(BLENDERS))
def bundled_geometry(request, tmp_path_factory):
    """End to end with the bundled model, measured in Blender on the evaluated meshes (a
    mug-sized cylinder lifted, carried and put down at 30 fps; tests/blender_geometry.py)."""
    if not BUNDLED.is_file():
        pytest.skip("no bundled model")
    need("bpy")
    tmp = tmp_path_factory.mktemp("geometry")
    zip_path, env = built_extension(tmp)
    out = tmp / "geometry.json"
    r = subprocess.run([BLENDERS[request.param], str(REPO / "tests" / "blender_geometry.py"), str(zip_path), str(out)],
                       env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0 and "DONE" in r.stdout, r.stdout[-3000:] + r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["result"] == ["FINISHED"] and res["frames_needing_support"] > 60
    assert res.get("blender", "").startswith(request.param), res.get("blender")
    return res


def test_bundled_model_holds_the_object_in_blender(bundled_geometry):
    """In >= 90% of the frames where the object moves or is lifted, a hand vertex of the evaluated
    character is within 1.5 cm of the evaluated object surface."""
    assert bundled_geometry["held_share"] >= 0.9, bundled_geometry["held_share"]


def test_bundled_model_grasps_with_the_chosen_hand_in_blender(bundled_geometry):
    """The operator's Hand setting (LEFT) reaches the core: the left hand holds (the first, Auto
    run held mostly with the right), and the character replaced the first one."""
    g = bundled_geometry["left"]
    assert g["result"] == ["FINISHED"] and g["rigs"] == 1, str(g)
    assert g["held_share"] >= 0.9 and g["deepest_cm"] <= 1.0, g
    assert g["left_share"] >= 0.8 and g["right_share"] <= 0.2, g


def test_bundled_model_never_sinks_more_than_1_2cm(bundled_geometry):
    """The deepest hand vertex inside the object over the whole clip (the model alone sank up to
    2.1 cm; with the grasp lock's un-sinking every frame is under 0.25 cm but one or two while the
    grip settles on the resting cup, 0.8-1.0 cm: a known defect, bounded here)."""
    print("deepest hand vertex inside the object (cm):", bundled_geometry["deepest_cm"],
          "held share:", bundled_geometry["held_share"])
    assert bundled_geometry["deepest_cm"] <= 1.2, bundled_geometry["deepest_cm"]
    rows = bundled_geometry["rows"]
    assert sum(r["deep"] > 0.0025 for r in rows) <= 3, [(r["frame"], r["deep"]) for r in rows if r["deep"] > 0.0025]


def test_export_fbx_and_gltf_reimport_the_same_motion(bundled_geometry):
    """Export Character: FBX and glTF each re-import (into an empty scene at the same frame rate;
    FBX with Animation Offset 0) as one armature with one take, every joint within 2 mm of the
    character on every frame, the grasped object not in the file, and the contacts as two tracks
    with the character's values on every frame; the scene is left as it was."""
    e = bundled_geometry["export"]
    assert e["export_FBX"] == ["FINISHED"] and e["export_GLB"] == ["FINISHED"]
    assert e["scene_unchanged_by_export"], e["export_state"]
    assert sum(e["contact_frames"].values()) > 30  # the character holds for part of the clip
    for fmt in ("FBX", "GLB"):
        r = e[f"reimport_{fmt}"]
        assert r["armatures"] == 1 and r["bones_matched"], r
        assert r["max_err_mm"] <= 2.0, (fmt, r)
        assert "Cup" not in r["meshes"] and any(m.endswith("_body") for m in r["meshes"]), r
        assert r["contact_left"] == 0 and r["contact_right"] == 0, r  # frames whose contact value differs
    assert len(e["reimport_FBX"]["armature_actions"]) == 1, e["reimport_FBX"]


def test_export_refuses_with_a_reason(bundled_geometry):
    e = bundled_geometry["export"]
    assert "generated character" in e["refused_not_character"], e["refused_not_character"]
    assert ".fbx, .glb or .gltf" in e["refused_extension"], e["refused_extension"]


def test_reduced_keys_are_few_bezier_within_5mm_and_still_hold(bundled_geometry):
    """Reduce Keys on the bundled model's motion: at most 30% of the keys, Bezier, every joint
    within 5 mm on every frame (Blender's evaluation), the object still held; the exact action
    kept, undo brings it back, and the NLA variant plays the same."""
    e = bundled_geometry["export"]
    assert e["reduce"] == ["FINISHED"] and e["exact_kept"]
    assert e["keys_share"] <= 0.30, e["keys_share"]
    assert e["bezier_share"] == 1.0
    assert e["reduced_max_err_mm"] <= 5.0, e["reduced_max_err_mm"]
    assert e["reduced_hold"]["held_share"] >= 0.9, e["reduced_hold"]
    assert e["undo_max_err_mm"] < 1e-3 and e["undo_action"] != e["reduced_action"]
    assert e["nla"]["action"] is None and len(e["nla"]["strips"]) == 1, e["nla"]
    assert e["nla_max_err_mm"] <= 5.0
    assert e["export_after_nla"] == "ran"  # a motion placed as an NLA strip still exports


def test_retarget_onto_mixamo_and_rigify_rigs_keeps_the_hold(bundled_geometry):
    """Retarget to Rig onto a Mixamo-named rig (A-pose, centimetres under a 0.01 object scale,
    longer arms) and Rigify's human metarig (taller): a marker on the rig's hand bone, put where
    the character's hand touches the cup, stays within 1.5 cm of it in >= 95% of the frames that
    need a hand; the rig's own action is kept unchanged; bad uses refused with a reason."""
    r = bundled_geometry["retarget"]
    for label in ("mixamo", "metarig"):
        assert r[label]["result"] == ["FINISHED"], r[label]
        assert r[label]["near_share"] >= 0.95, (label, r[label])
    assert r["own_action_kept"] and r["own_action_replaced"]
    assert r["unreal_detected"] == ["Unreal mannequin", 52]
    assert "generated character" in r["refused_self"], r["refused_self"]
    assert "NoSuchBone" in r["refused_map"], r["refused_map"]
