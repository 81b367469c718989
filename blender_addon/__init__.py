# SPDX-License-Identifier: GPL-3.0-or-later
"""DiffGrasp add-on: Generate Grasp in the 3D Viewport sidebar (tab "DiffGrasp").

bpy only here and in scene_io/compat; the work is done by diffgrasp_core (bundled in the
extension) through core_bridge. Interactive runs are modal with the core on a worker thread (Esc
cancels, progress in the status bar); in background mode the same operator runs synchronously."""
from __future__ import annotations

import threading
import time
from pathlib import Path

import bpy
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, FloatVectorProperty, IntProperty, PointerProperty,
                       StringProperty)

from . import core_bridge, export, keys, retarget, scene_io

SHAPES = {  # presets for the free body's 10 betas (beta0 ~ height, beta1 ~ build; see models/body/README.md)
    "AVERAGE": (0.0,) * 10,
    "TALL": (2.0,) + (0.0,) * 9,
    "SHORT": (-2.0,) + (0.0,) * 9,
    "BROAD": (0.0, 1.5) + (0.0,) * 8,
    "SLIM": (0.0, -1.5) + (0.0,) * 8,
}


def _prefs(context):
    addon = context.preferences.addons.get(__package__)
    return addon.preferences if addon else None


def _site_packages() -> str | None:
    """The extension's own folder for its dependencies, per Python version (binary wheels of one
    Python do not load in another, e.g. after a Blender upgrade)."""
    import sys

    try:
        return bpy.utils.extension_path_user(__package__, path=f"site-packages-py{sys.version_info[0]}{sys.version_info[1]}",
                                             create=True)
    except (ValueError, AttributeError, RuntimeError):  # not installed as an extension (tests, scripts)
        return None


class DIFFGRASP_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = __package__

    smplx_dir: StringProperty(
        name="SMPL-X folder",
        description="Folder holding smplx/SMPLX_{NEUTRAL,MALE,FEMALE}.npz from smpl-x.is.tue.mpg.de; "
                    "empty = the bundled free body",
        subtype="DIR_PATH", default="")

    def draw(self, context):
        col = self.layout.column()
        col.prop(self, "smplx_dir")
        col.label(text="Leave empty to use the bundled free body (CC0, built from MakeHuman).")
        status = core_bridge.dependency_status()
        if status:
            col.label(text=status, icon="ERROR")
            col.operator(DIFFGRASP_OT_install_dependencies.bl_idname, icon="IMPORT")


def _apply_shape(self, context):
    if self.shape != "CUSTOM":
        self.betas = SHAPES[self.shape]


def _fill_manual_range(self, context):
    """Unticking "Object's animated range" the first time fills the frames with the scene's range
    (not 1-120); values the user has set are kept."""
    if not self.use_scene_range and not (self.is_property_set("frame_start") or self.is_property_set("frame_end")):
        scene = self.id_data
        self.frame_start, self.frame_end = scene.frame_start, scene.frame_end


def _grasp_target_poll(self, ob) -> bool:
    """The Object picker lists what can be grasped: meshes (and curves, text: read through their
    mesh), not the characters this add-on made."""
    return scene_io.target_problem(ob) is None


def lock_applies(s) -> bool:
    """Whether "Lock hands to the object" does anything with these settings: the core runs the
    lock only on the fast sampler with some guidance on (api._generate)."""
    return s.quality == "FAST" and (s.guide_gs or s.guide_ho or s.guide_feet)


BODY_ITEMS = [("FREE", "Free body", "The bundled body (CC0, built from MakeHuman), in the SMPL-X format"),
              ("SMPLX", "SMPL-X files", "Your own SMPL-X body files (the folder set in the add-on preferences)")]
GENDER_ITEMS = [("neutral", "Neutral", "SMPLX_NEUTRAL.npz"), ("male", "Male", "SMPLX_MALE.npz"),
                ("female", "Female", "SMPLX_FEMALE.npz")]
SHAPE_ITEMS = [("AVERAGE", "Average", "The average body"), ("TALL", "Tall", "Taller than average"),
               ("SHORT", "Short", "Shorter than average"), ("BROAD", "Broad", "A broader, heavier build"),
               ("SLIM", "Slim", "A slimmer build"), ("CUSTOM", "Custom", "Set the 10 shape values (Betas) yourself")]
TIPS = {  # tooltips shared by the panel's settings and the operator's properties
    "frame_start": "The first frame of the generated motion",
    "frame_end": "The last frame of the generated motion",
    "body": "Which body the character gets",
    "gender": "Which of your SMPL-X body files: neutral, male or female",
    "betas": "The body's 10 shape values (SMPL-X betas, about -3..3): the first mostly changes the height, the "
             "second the build, the others finer proportions",
    "start_empty": "Optional Empty where the character stands at the first frame: its location places the hips, its "
                   "-Y axis (the way Blender's Front view looks) is the way the character faces",
    "replace": "Remove the characters generated earlier for this object once the new one is built (off: the new one "
               "is added beside them)",
}


class DiffGraspSettings(bpy.types.PropertyGroup):
    target: PointerProperty(name="Object", type=bpy.types.Object, poll=_grasp_target_poll,
                            description="The animated object the character grasps: a mesh (curves and text are used "
                                        "through their mesh). Empty: the active object")
    use_scene_range: BoolProperty(name="Object's animated range", default=True, update=_fill_manual_range,
                                  description="On: from the object's first to its last keyframe (its parents' keys "
                                              "count; the scene's range where it has none). Off: the frames below")
    frame_start: IntProperty(name="First frame", default=1, description=TIPS["frame_start"])
    frame_end: IntProperty(name="Last frame", default=120, description=TIPS["frame_end"])
    body: EnumProperty(name="Body", items=BODY_ITEMS, description=TIPS["body"])
    gender: EnumProperty(name="Gender", items=GENDER_ITEMS, description=TIPS["gender"])
    shape: EnumProperty(name="Shape", update=_apply_shape, items=SHAPE_ITEMS,
                        description="The character's proportions: a preset, or Custom to set the shape values")
    betas: FloatVectorProperty(name="Betas", size=10, default=(0.0,) * 10, soft_min=-3, soft_max=3,
                               description=TIPS["betas"])
    start_empty: PointerProperty(name="Stand at", type=bpy.types.Object, description=TIPS["start_empty"],
                                 poll=lambda self, ob: ob.type == "EMPTY")
    pin_seed: BoolProperty(name="Pin seed", default=False,
                           description="Keep this seed for every Generate (to repeat a result, or change one setting "
                                       "and compare); off: each Generate uses the seed shown, then moves it on")
    replace: BoolProperty(name="Replace previous", default=False, description=TIPS["replace"])
    last_metrics: StringProperty(default="")
    last_seed: IntProperty(default=-1)  # the seed of the last result (-1: none yet)
    rig: PointerProperty(name="Your rig", type=bpy.types.Object,
                         poll=lambda self, ob: ob.type == "ARMATURE" and not ob.get(scene_io.MARK),
                         description="Your own armature (Rigify metarig, Mixamo or Unreal mannequin names are "
                                     "recognised) to receive the character's motion, in a new action")
    bone_map: PointerProperty(name="Bone map", type=bpy.types.Text,
                              description="Optional: a text of JSON {SMPL-X joint: your bone} over the recognised "
                                          "names (Write Bone Map starts one from them)")


SEED_LIMIT = 2 ** 31  # Blender's IntProperty is 32-bit


def next_seed(seed: int, candidates: int) -> int:
    """The seed after a run of ``candidates`` (seeds seed .. seed + candidates - 1 were used)."""
    return (int(seed) + max(1, int(candidates))) % SEED_LIMIT


RESULT_LINES = (  # (metric from diffgrasp_core metrics.py / naturalness.py, what an animator reads, format)
    ("hold_ratio", "Held (firm grip)", lambda v: f"{100 * v:.0f}% of frames"),
    ("support_ratio", "A hand on it", lambda v: f"{100 * v:.0f}% of frames"),
    ("hand_penetration_p95_mm", "Hands into the object", lambda v: f"{v:.1f} mm"),
    ("in_grasp_sliding_mm_s", "Hands sliding on it", lambda v: f"{v:.0f} mm/s"),
    ("foot_skate_planted_mm_s", "Feet skating", lambda v: f"{v:.0f} mm/s"),
    ("body_object_penetration_max_mm", "Object through the body", lambda v: f"{v:.0f} mm"),
    ("lean_back_deg", "Leaning back", lambda v: f"{v:.0f}\u00b0"),
    ("pops", "Pops (joint snaps)", lambda v: f"{v:.0f}"),
    ("joint_out_of_range_pct", "Joints past their range", lambda v: f"{v:.1f}% of the time"),
    ("steps", "Steps taken", lambda v: f"{v:.0f}"),
)


def result_lines(metrics: dict) -> list[tuple[str, str]]:
    """(label, value) rows for the panel's "Last result" box, in words an animator reads; a metric
    the motion does not have, or one that does not apply (NaN), is left out."""
    import math

    out = []
    for key, label, fmt in RESULT_LINES:
        v = metrics.get(key)
        if isinstance(v, (int, float)) and math.isfinite(v):
            out.append((label, fmt(v)))
    return out


def generate_blocker(context) -> str | None:
    """Why Generate cannot run now (None: it can): the button is greyed with this as its tooltip.
    Scripts name their object (``object_name``), which poll() cannot see: the object is checked
    here only in the 3D Viewport (the panel, F3 there); elsewhere the operator itself refuses a bad
    one with the same message."""
    if DIFFGRASP_OT_generate_grasp.running:
        return "a grasp is being generated: wait for it to finish, or press Esc to cancel it"
    area = getattr(context, "area", None)
    if area is None or area.type != "VIEW_3D":
        return None
    s = getattr(context.scene, "diffgrasp", None)
    return scene_io.target_problem((s.target if s is not None else None) or context.active_object)


def _settings_dict(op) -> dict:
    opts = core_bridge.options()
    keys = ("frame_start", "frame_end", "body", "gender", "replace") + tuple(n for n, _, _ in opts.addon_properties())
    d = {k: getattr(op, k) for k in keys}
    d["betas"] = tuple(op.betas)
    return d


def _start_from_empty(ob, frame: int, context) -> tuple | None:
    if ob is None:
        return None
    import math

    scene = context.scene
    keep = scene.frame_current, scene.frame_subframe
    try:
        scene.frame_set(frame)
        M = ob.evaluated_get(context.evaluated_depsgraph_get()).matrix_world.copy()
    finally:
        scene.frame_set(keep[0], subframe=keep[1])
    front = -M.col[1].xyz  # the Empty's -Y axis is the body's front (Blender's front view)
    unit = scene_io.metres_per_unit(scene)
    return (float(M.translation.x) * unit, float(M.translation.y) * unit, math.atan2(front.y, front.x))


class DIFFGRASP_OT_generate_grasp(bpy.types.Operator):
    """Generate an SMPL-X character grasping the object over the frame range"""
    bl_idname = "diffgrasp.generate_grasp"
    bl_label = "Generate Grasp"
    # UNDO without REGISTER: the result is one undo step, but there is no Adjust Last Operation
    # panel (changing a value there would re-run a whole generation synchronously, with no
    # progress and no Esc); Blender offers that panel only to operators with both flags
    bl_options = {"UNDO"}

    object_name: StringProperty(name="Object", description="Object to grasp (default: the active object)")
    frame_start: IntProperty(name="First frame", default=-1,
                             description="First frame (unset, or First and Last both -1: the object's animated range)")
    frame_end: IntProperty(name="Last frame", default=-1, description="Last frame (unset: the object's animated range)")
    body: EnumProperty(name="Body", items=BODY_ITEMS, description=TIPS["body"])
    gender: EnumProperty(name="Gender", items=GENDER_ITEMS, description=TIPS["gender"])
    betas: FloatVectorProperty(name="Betas", size=10, default=(0.0,) * 10, description=TIPS["betas"])
    start_empty: StringProperty(name="Stand at Empty", description="Name of an Empty where the character stands at the "
                                                                   "first frame, facing its -Y axis (optional)")
    replace: BoolProperty(name="Replace previous", default=False, description=TIPS["replace"])
    model: StringProperty(name="Model folder", default="", description="Empty: the bundled model")
    export_path: StringProperty(name="Export .npz", default="", subtype="FILE_PATH",
                                description="Also write the motion as an SMPL-X .npz (AMASS layout) here")
    use_panel: BoolProperty(name="Use the panel's settings", default=False, options={"HIDDEN", "SKIP_SAVE"},
                            description="Take the settings from the DiffGrasp panel, as its button does (the panel's "
                                        "seed then moves on unless pinned); invoking always does")

    running = False  # one generation at a time (poll() greys the button while one runs)
    _thread = None
    _timer = None
    _cancel = None

    @classmethod
    def poll(cls, context):
        reason = generate_blocker(context)
        if reason:
            if hasattr(cls, "poll_message_set"):
                cls.poll_message_set(reason)
            return False
        return True

    # --- shared steps ---
    def _prepare(self, context):
        """Main thread: read the scene into plain data. Returns (core, request, settings) or raises."""
        c = core_bridge.core()
        ob = bpy.data.objects.get(self.object_name) if self.object_name else context.active_object
        if self.object_name and ob is None:
            raise scene_io.SceneError(f"no object named '{self.object_name}' in this file")
        if ob is None:
            raise scene_io.SceneError("no object chosen: select the animated object to grasp")
        if ob.get(scene_io.MARK):
            raise scene_io.SceneError(f"'{ob.name}' is a generated character, not an object to grasp")
        # a bound left unset (or both at -1, the panel's "animated range") comes from the object's
        # keyframes; any other value is a frame, negative ones included
        both_auto = self.frame_start == -1 and self.frame_end == -1
        lo = None if both_auto or not self.properties.is_property_set("frame_start") else self.frame_start
        hi = None if both_auto or not self.properties.is_property_set("frame_end") else self.frame_end
        if lo is None or hi is None:
            rng = scene_io.animated_range(ob)
            if rng is None:
                rng = (context.scene.frame_start, context.scene.frame_end)
            lo = rng[0] if lo is None else lo
            hi = rng[1] if hi is None else hi
        track = scene_io.read_object(context, ob, lo, hi)
        st = _settings_dict(self)
        if self.start_empty:
            emp = bpy.data.objects.get(self.start_empty)
            if emp is None or emp.type != "EMPTY":
                raise scene_io.SceneError(f"Stand at: '{self.start_empty}' is not an Empty in this file")
            st["start"] = _start_from_empty(emp, lo, context)
        prefs = _prefs(context)
        st["smplx_dir"] = prefs.smplx_dir if prefs else ""
        if self.body == "SMPLX" and not st["smplx_dir"]:
            raise scene_io.SceneError("SMPL-X body chosen but no SMPL-X folder set in the add-on preferences")
        st["model"] = self.model
        req = core_bridge.make_request(c, track, st)
        return c, req, st, ob

    def _build(self, context, c, motion, st, ob_name: str):
        """Main thread: write the result into the scene (and the .npz if asked). The object is
        looked up by name: during an interactive run it may have been deleted or undone."""
        if self.export_path:
            try:
                motion.save(bpy.path.abspath(self.export_path))
            except OSError as e:
                raise scene_io.SceneError(f"cannot write the .npz {self.export_path}: {e.strerror or e}") from e
        ob = bpy.data.objects.get(ob_name)
        if ob is None:
            raise scene_io.SceneError(f"'{ob_name}' was removed while the grasp was generated: nothing was added"
                                      + (" (the .npz was written)" if self.export_path else ""))
        t_build = time.perf_counter()
        data = core_bridge.character_data(c, motion, core_bridge.body_folder(c, st), motion.gender)
        old = [o for o in bpy.data.objects if o.get(scene_io.MARK) and o.get("diffgrasp_target") == ob.name] \
            if st["replace"] else []
        base = f"DiffGrasp_{ob.name}"
        rig = scene_io.build_character(context, data, name=base)  # the previous one goes only once this worked
        if old:
            scene_io.remove_generated(old)
            if rig.name != base and base not in bpy.data.objects:
                rig.name = base
                for child in rig.children:
                    child.name = base + "_body"
        if rig.name not in context.view_layer.objects:
            self.report({"WARNING"}, f"the '{scene_io.COLLECTION}' collection is excluded from this view layer: "
                                     f"tick it in the Outliner to see {rig.name}")
        rig["diffgrasp_target"] = ob.name
        rig["diffgrasp_seed"] = int(st["seed"])  # with the same settings (candidates too), this seed repeats it
        import json as _json

        timings = dict(motion.timings, blender_write=time.perf_counter() - t_build)
        rig["diffgrasp_timings"] = _json.dumps({k: round(v, 4) for k, v in timings.items()})
        for child in rig.children:
            child["diffgrasp_target"] = ob.name
        settings = getattr(context.scene, "diffgrasp", None)
        import json

        summary = json.dumps({k: round(v, 4) for k, v in motion.metrics.items()})
        if settings is not None:
            settings.last_metrics = summary
            settings.last_seed = int(st["seed"])
            # the next click gives a new variation (unless pinned, or the seed was edited meanwhile)
            if self.use_panel and not settings.pin_seed and settings.seed == st["seed"]:
                settings.seed = next_seed(st["seed"], st["candidates"])
        for w in motion.warnings:
            self.report({"WARNING"}, w)
        m = motion.metrics
        self.report({"INFO"}, f"DiffGrasp: {rig.name}, {len(motion.frames)} frames in {motion.timings['total']:.1f} s; "
                              f"held {100 * m.get('hold_ratio', 1.0):.0f}% of the frames that need a hand, "
                              f"penetration p95 {m['hand_penetration_p95_mm']:.1f} mm")
        return rig

    def _fail(self, e) -> set:
        self.report({"ERROR"}, str(e))
        return {"CANCELLED"}

    # --- background / scripted: synchronous ---
    def execute(self, context):
        cls = DIFFGRASP_OT_generate_grasp
        if cls.running:  # poll() refuses this too; a call from inside a running one lands here
            return self._fail(generate_blocker(context))
        cls.running = True
        try:
            if self.use_panel:
                self._use_panel_settings(context)
            return self._execute(context)
        finally:
            cls.running = False

    def _use_panel_settings(self, context):
        """The panel's settings into this run's properties (model and export_path stay as given)."""
        s = context.scene.diffgrasp
        self.use_panel = True
        target = s.target or context.active_object
        self.object_name = target.name if target else ""
        if s.use_scene_range:
            self.frame_start = self.frame_end = -1
        else:
            self.frame_start, self.frame_end = s.frame_start, s.frame_end
        opts = core_bridge.options()
        for k in ("body", "gender", "replace") + tuple(n for n, _, _ in opts.addon_properties()):
            setattr(self, k, getattr(s, k))
        self.betas = s.betas
        self.start_empty = s.start_empty.name if s.start_empty else ""

    def _execute(self, context):
        try:
            c, req, st, ob = self._prepare(context)
        except (core_bridge.MissingDependencies, scene_io.SceneError) as e:
            return self._fail(e)
        except ValueError as e:  # the core's RequestError and friends
            return self._fail(e)
        last = [-1.0]
        t0 = time.time()

        def progress(f, stage):
            if f - last[0] >= 0.1 or f >= 1.0:
                last[0] = f
                print(f"[DiffGrasp] {f * 100:3.0f}% {stage} ({time.time() - t0:.1f} s)", flush=True)

        try:
            motion = c.api.generate(req, progress=progress)
        except ValueError as e:
            return self._fail(e)
        except c.guidance.Cancelled:
            return self._fail("cancelled")
        try:
            self._build(context, c, motion, st, ob.name)
        except scene_io.SceneError as e:
            return self._fail(e)
        return {"FINISHED"}

    # --- interactive: modal with a worker thread ---
    def invoke(self, context, event):
        if DIFFGRASP_OT_generate_grasp.running:
            return self._fail(generate_blocker(context))
        self.use_panel = True
        if bpy.app.background:
            return self.execute(context)
        self._use_panel_settings(context)
        try:
            self._c, self._req, self._st, ob = self._prepare(context)
        except (core_bridge.MissingDependencies, ValueError) as e:
            return self._fail(e)
        self._ob_name = ob.name  # by name: the object may be deleted (or undone) while this runs
        self._cancel = threading.Event()
        self._state = {"frac": 0.0, "stage": "starting", "result": None, "error": None}
        self._t0 = time.time()

        def work():
            try:
                self._state["result"] = self._c.api.generate(
                    self._req, progress=lambda f, s: self._state.update(frac=f, stage=s), cancel=self._cancel)
            except Exception as e:  # reported on the main thread
                self._state["error"] = e

        self._thread = threading.Thread(target=work, daemon=True)
        DIFFGRASP_OT_generate_grasp.running = True  # cleared in _finish, on every way out
        self._thread.start()
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.2, window=context.window)
        wm.progress_begin(0, 100)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _finish(self, context):
        DIFFGRASP_OT_generate_grasp.running = False
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)

    def cancel(self, context):
        """Blender ends the modal run itself (a file is opened, the window closes): stop the worker."""
        if self._cancel is not None:
            self._cancel.set()
        self._finish(context)

    def modal(self, context, event):
        if event.type == "ESC":
            self._cancel.set()
        if event.type != "TIMER" and event.type != "ESC":
            return {"PASS_THROUGH"}
        st = self._state
        if self._thread.is_alive():
            f = st["frac"]
            el = time.time() - self._t0
            eta = el / f * (1 - f) if f > 0.03 else 0
            context.window_manager.progress_update(int(f * 100))
            msg = "cancelling..." if self._cancel.is_set() else f"{f * 100:.0f}% {st['stage']}, ETA {eta:.0f} s (Esc cancels)"
            context.workspace.status_text_set(f"DiffGrasp: {msg}")
            return {"RUNNING_MODAL"}
        self._finish(context)
        if self._cancel.is_set():
            self.report({"INFO"}, "DiffGrasp: cancelled, nothing changed")
            return {"CANCELLED"}
        if st["error"] is not None:
            return self._fail(st["error"])
        try:
            self._build(context, self._c, st["result"], self._st, self._ob_name)
        except scene_io.SceneError as e:
            return self._fail(e)
        return {"FINISHED"}


class DIFFGRASP_OT_install_dependencies(bpy.types.Operator):
    """Install PyTorch (CPU) and the core's other dependencies into this extension's own folder"""
    bl_idname = "diffgrasp.install_dependencies"
    bl_label = "Install Dependencies"

    _timer = None
    _proc = None
    running = False  # one pip at a time (the panel still shows the button while it runs)

    def _plan(self):
        """(pip command, log path, target folder), or None after reporting why not."""
        import platform
        import sys

        import numpy

        if not bpy.app.online_access:
            self.report({"ERROR"}, "Blender is set to offline (Preferences > System > Network): allow online access, "
                                   "or install an offline build of the extension with bundled wheels")
            return None
        target = _site_packages()
        if target is None:
            self.report({"ERROR"}, "the add-on is not installed as an extension: install the built zip first")
            return None
        if platform.system() == "Darwin" and platform.machine() == "x86_64":
            self.report({"ERROR"}, "PyTorch 2.13 has no build for Intel Macs: DiffGrasp needs an Apple-silicon Mac, "
                                   "Linux or Windows (x86-64)")
            return None
        # numpy pinned to the one Blender ships (pip --target resolves its own; scipy must match it)
        pkgs = ["torch==2.13.0", f"numpy=={numpy.__version__}", "scipy", "trimesh", "safetensors", "libigl==2.6.3"]
        log = Path(target).parent / "install_dependencies.log"
        cmd = [sys.executable, "-m", "pip", "install", "--disable-pip-version-check", "--target", target,
               "--upgrade", *pkgs, "--index-url", "https://download.pytorch.org/whl/cpu",
               "--extra-index-url", "https://pypi.org/simple"]
        print(f"[DiffGrasp] installing {', '.join(pkgs)} into {target} (a few minutes; log: {log})", flush=True)
        return cmd, log, target

    def _done(self, returncode, log, target):
        if returncode != 0:
            lines = log.read_text(errors="replace").splitlines()
            err = [ln for ln in lines if ln.startswith("ERROR")] or lines or ["(no output)"]
            hint = " (Blender's Python has no pip: run its python -m ensurepip)" if "No module named pip" in "\n".join(lines) else ""
            self.report({"ERROR"}, f"pip failed: {err[-1][:200]}{hint}; the whole log: {log}")
            return {"CANCELLED"}
        core_bridge.user_site(target)
        status = core_bridge.dependency_status(refresh=True, deep=True)  # the panel checks again, and for real
        if status:
            self.report({"ERROR"}, f"installed, but still not importable: {status} (restart Blender)")
            return {"CANCELLED"}
        self.report({"INFO"}, "DiffGrasp dependencies installed")
        return {"FINISHED"}

    def execute(self, context):  # blocking: background mode and scripts
        import subprocess

        plan = self._plan()
        if plan is None:
            return {"CANCELLED"}
        cmd, log, target = plan
        with open(log, "w") as f:
            r = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, text=True)
        return self._done(r.returncode, log, target)

    # interactive: pip runs as a child process, Blender stays responsive; Esc stops it
    def invoke(self, context, event):
        import subprocess

        if bpy.app.background:
            return self.execute(context)
        if DIFFGRASP_OT_install_dependencies.running:
            self.report({"WARNING"}, "DiffGrasp: the dependencies are being installed already (see the status bar)")
            return {"CANCELLED"}
        plan = self._plan()
        if plan is None:
            return {"CANCELLED"}
        self._cmd, self._log, self._target = plan
        self._logf = open(self._log, "w")
        try:
            self._proc = subprocess.Popen(self._cmd, stdout=self._logf, stderr=subprocess.STDOUT, text=True)
        except OSError as e:
            self._logf.close()
            self.report({"ERROR"}, f"could not start pip: {e}")
            return {"CANCELLED"}
        self._t0 = time.time()
        DIFFGRASP_OT_install_dependencies.running = True
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.5, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _stop(self, context):
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None
        self._logf.close()
        DIFFGRASP_OT_install_dependencies.running = False
        context.workspace.status_text_set(None)

    def modal(self, context, event):
        if event.type == "ESC" and event.value == "PRESS":
            self._proc.terminate()
            self._proc.wait()
            self._stop(context)
            self.report({"WARNING"}, f"DiffGrasp: installation stopped (partly installed files stay in {self._target}; "
                                     "run Install Dependencies again to finish)")
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        rc = self._proc.poll()
        if rc is None:
            last = ""
            try:
                lines = self._log.read_text(errors="replace").splitlines()
                last = lines[-1][:80] if lines else ""
            except OSError:
                pass
            context.workspace.status_text_set(f"DiffGrasp: installing dependencies, {time.time() - self._t0:.0f} s "
                                              f"(Esc stops) {last}")
            return {"RUNNING_MODAL"}
        self._stop(context)
        return self._done(rc, self._log, self._target)


EXPORT_FORMATS = [("FBX", "FBX (.fbx)", "Autodesk FBX: one take, the character's own animation"),
                  ("GLB", "glTF Binary (.glb)", "glTF 2.0 in one file, every skin influence kept"),
                  ("GLTF", "glTF Separate (.gltf + .bin)", "glTF 2.0 as JSON with a binary buffer")]
EXPORT_EXT = {"FBX": ".fbx", "GLB": ".glb", "GLTF": ".gltf"}


def _generated_character(context):
    """The generated character the active object belongs to, or (None, why not)."""
    rig = export.character_of(context.active_object)
    if rig is None or not rig.get(scene_io.MARK):
        return None, "Select a generated character (its armature or body)"
    return rig, None


class _OnCharacter:
    """Operators on the active generated character: greyed, with what to select, without one."""

    @classmethod
    def poll(cls, context):
        rig, why = _generated_character(context)
        if why and hasattr(cls, "poll_message_set"):
            cls.poll_message_set(why)
        return rig is not None


class DIFFGRASP_OT_export_character(_OnCharacter, bpy.types.Operator):
    """Export the selected generated character (armature, body and contact tracks) to FBX or glTF: its own
    animation only, as one take on the action's frames; the grasped object and other actions stay out"""
    bl_idname = "diffgrasp.export_character"
    bl_label = "Export Character"
    bl_options = {"REGISTER"}

    filepath: StringProperty(name="File", subtype="FILE_PATH", description="Where to write (.fbx, .glb or .gltf)")
    file_format: EnumProperty(name="Format", items=EXPORT_FORMATS, default="FBX",
                              description="File format (the file name's extension follows it)")
    filter_glob: StringProperty(default="*.fbx;*.glb;*.gltf", options={"HIDDEN"})
    check_existing: BoolProperty(default=True, options={"HIDDEN"})

    def _with_extension(self, path: str) -> str:
        p = Path(path)
        ext = EXPORT_EXT[self.file_format]
        return str(p.with_suffix(ext) if p.suffix.lower() in export.FORMATS else Path(path + ext))

    def check(self, context):  # the file browser: keep the extension in step with the format
        new = self._with_extension(self.filepath) if self.filepath else self.filepath
        changed = new != self.filepath
        self.filepath = new
        return changed

    def invoke(self, context, event):
        rig, _ = _generated_character(context)
        if not self.filepath:
            folder = Path(bpy.data.filepath).parent if bpy.data.filepath else Path.home()
            self.filepath = str(folder / (bpy.path.clean_name(rig.name) + EXPORT_EXT[self.file_format]))
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        rig, why = _generated_character(context)
        if why:
            self.report({"ERROR"}, why)
            return {"CANCELLED"}
        path = self.filepath
        if Path(path).suffix.lower() not in export.FORMATS:
            path = self._with_extension(path)
        try:
            out = export.export_character(context, rig, bpy.path.abspath(path))
        except scene_io.SceneError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Exported {rig.name} to {out}")
        return {"FINISHED"}


class DIFFGRASP_OT_reduce_keys(_OnCharacter, bpy.types.Operator):
    """Replace the character's keys on every frame by sparse Bezier keys an animator can edit, every joint
    within the error below on every frame; the exact action stays in the file"""
    bl_idname = "diffgrasp.reduce_keys"
    bl_label = "Reduce Keys"
    bl_options = {"REGISTER", "UNDO"}  # cheap to redo: Adjust Last Operation changes the bound

    max_error: FloatProperty(name="Max joint error (mm)", default=5.0, min=0.1, max=100.0,
                             description="No joint of the reduced motion is further than this from the exact "
                                         "motion on any frame")
    as_nla: BoolProperty(name="As NLA strip", default=False,
                         description="Place the reduced action as a strip on a new NLA track (to layer or blend "
                                     "it with other actions) instead of as the active action")

    def execute(self, context):
        rig, why = _generated_character(context)
        if why:
            self.report({"ERROR"}, why)
            return {"CANCELLED"}
        try:
            r = keys.reduce_keys(context, rig, self.max_error, nla=self.as_nla)
        except scene_io.SceneError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"{r['keys_after']:,} keys of {r['keys_before']:,} "
                              f"({100 * r['keys_after'] / max(r['keys_before'], 1):.0f}%), joints within "
                              f"{r['max_error_mm']:.1f} mm; the exact action '{r['exact']}' is kept")
        return {"FINISHED"}


def _map_from_text(text) -> dict | None:
    return retarget.read_map(text.as_string()) if text is not None else None


class DIFFGRASP_OT_retarget(_OnCharacter, bpy.types.Operator):
    """Put the selected character's motion on your own rig (the panel's Your Rig) in a new action: bones
    matched by name, rest poses aligned, the hands kept where the character's hands hold the object"""
    bl_idname = "diffgrasp.retarget"
    bl_label = "Retarget to Rig"
    bl_options = {"REGISTER", "UNDO"}

    rig_name: StringProperty(name="Rig", default="",
                             description="Name of the armature to key (empty: the panel's Your Rig)")
    bone_map_text: StringProperty(name="Bone map", default="",
                                  description="Name of a text holding a JSON bone map (empty: the panel's)")

    def execute(self, context):
        src, why = _generated_character(context)
        s = context.scene.diffgrasp
        rig = bpy.data.objects.get(self.rig_name) if self.rig_name else s.rig
        text = bpy.data.texts.get(self.bone_map_text) if self.bone_map_text else s.bone_map
        problem = why or (f"no object named '{self.rig_name}'" if self.rig_name and rig is None else None)
        if self.bone_map_text and text is None:
            problem = f"no text named '{self.bone_map_text}' for the bone map"
        if problem:
            self.report({"ERROR"}, problem)
            return {"CANCELLED"}
        try:
            r = retarget.retarget(context, src, rig, _map_from_text(text))
        except scene_io.SceneError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        msg = f"{rig.name}: {r['bones']} bones ({r['preset']}), {r['frames']} frames, action '{r['action']}'"
        if r["constrained_bones"]:
            self.report({"WARNING"}, msg + f"; constraints on {', '.join(r['constrained_bones'][:4])} override "
                                           "the keys (turn them off, or bake)")
        else:
            self.report({"INFO"}, msg)
        return {"FINISHED"}


class DIFFGRASP_OT_write_bone_map(bpy.types.Operator):
    """Write the bone map found for Your Rig into a new text (edit it, then pick it as the Bone Map)"""
    bl_idname = "diffgrasp.write_bone_map"
    bl_label = "Write Bone Map"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        s = getattr(context.scene, "diffgrasp", None)
        if s is None or s.rig is None:
            if hasattr(cls, "poll_message_set"):
                cls.poll_message_set("Choose Your Rig first")
            return False
        return True

    def execute(self, context):
        import json

        s = context.scene.diffgrasp
        preset, mp = retarget.detect_map(s.rig)
        full = {j: mp.get(j, "") for j in sorted(set(retarget.PRESETS["Mixamo"]) | set(mp))}
        text = bpy.data.texts.new(f"{s.rig.name} bone map")
        text.write(json.dumps(full, indent=1) + "\n")
        s.bone_map = text
        self.report({"INFO"}, f"'{text.name}': {len(mp)} of {len(full)} joints found"
                              + (f" ({preset} names)" if preset else "") + "; an empty name leaves a joint out")
        return {"FINISHED"}


class DIFFGRASP_PT_panel(bpy.types.Panel):
    bl_label = "DiffGrasp"
    bl_idname = "DIFFGRASP_PT_panel"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "DiffGrasp"

    def draw(self, context):
        s = context.scene.diffgrasp
        lay = self.layout
        status = core_bridge.dependency_status()  # cached: no import in draw()
        if status:
            lay.label(text="Dependencies missing", icon="ERROR")
            lay.label(text=status)
            lay.operator(DIFFGRASP_OT_install_dependencies.bl_idname, icon="IMPORT")
            return
        col = lay.column()
        col.prop(s, "target")
        if s.target is None:
            col.label(text=f"(active: {context.active_object.name if context.active_object else 'none'})")
        col.prop(s, "use_scene_range")
        if not s.use_scene_range:
            row = col.row(align=True)
            row.prop(s, "frame_start")
            row.prop(s, "frame_end")
        box = lay.box()
        box.prop(s, "body")
        if s.body == "SMPLX":
            box.prop(s, "gender")
        box.prop(s, "shape")
        if s.shape == "CUSTOM":
            box.prop(s, "betas")
        lay.prop(s, "start_empty")
        lay.prop(s, "hand")
        lay.prop(s, "quality")
        g = lay.column(heading="Corrections")
        g.prop(s, "guide_gs")
        g.prop(s, "guide_ho")
        g.prop(s, "guide_feet")
        lock = g.column()
        lock.active = lock_applies(s)  # greyed where the core does not run the lock
        lock.prop(s, "lock_grasp")
        if not lock.active:
            lock.label(text="The lock needs a correction on" if s.quality == "FAST"
                       else "The lock runs with Fast quality only", icon="INFO")
        row = lay.row(align=True)
        row.prop(s, "seed")
        row.prop(s, "pin_seed", text="", icon="PINNED" if s.pin_seed else "UNPINNED")
        lay.prop(s, "candidates")
        lay.prop(s, "max_minutes")
        lay.prop(s, "replace")
        lay.operator(DIFFGRASP_OT_generate_grasp.bl_idname, icon="HAND")
        reason = generate_blocker(context)
        if reason:
            lay.label(text=reason, icon="INFO")
        if s.last_metrics:
            import json

            box = lay.box()
            box.label(text="Last result")
            for label, value in result_lines(json.loads(s.last_metrics)):
                split = box.split(factor=0.6)
                split.label(text=label)
                split.label(text=value)
            if s.last_seed >= 0:
                row = box.row()
                row.label(text=f"Seed {s.last_seed}")
                row.operator(DIFFGRASP_OT_pin_last_seed.bl_idname, icon="PINNED")
        box = lay.box()
        rig, why = _generated_character(context)
        box.label(text=f"Character: {rig.name}" if rig else why, icon="ARMATURE_DATA")
        row = box.row(align=True)
        row.operator(DIFFGRASP_OT_reduce_keys.bl_idname, icon="IPO_BEZIER")
        row.operator(DIFFGRASP_OT_export_character.bl_idname, icon="EXPORT")
        box.prop(s, "rig")
        row = box.row(align=True)
        row.prop(s, "bone_map")
        row.operator(DIFFGRASP_OT_write_bone_map.bl_idname, text="", icon="TEXT")
        box.operator(DIFFGRASP_OT_retarget.bl_idname, icon="ARMATURE_DATA")


class DIFFGRASP_OT_pin_last_seed(bpy.types.Operator):
    """Set the seed to the last result's and pin it: Generate with the same settings repeats that result"""
    bl_idname = "diffgrasp.pin_last_seed"
    bl_label = "Pin This Seed"
    bl_options = {"UNDO", "INTERNAL"}

    @classmethod
    def poll(cls, context):
        s = getattr(context.scene, "diffgrasp", None)
        return s is not None and s.last_seed >= 0

    def execute(self, context):
        s = context.scene.diffgrasp
        s.seed, s.pin_seed = s.last_seed, True
        return {"FINISHED"}


classes = (DIFFGRASP_AP_preferences, DiffGraspSettings, DIFFGRASP_OT_generate_grasp,
           DIFFGRASP_OT_install_dependencies, DIFFGRASP_OT_pin_last_seed, DIFFGRASP_OT_export_character,
           DIFFGRASP_OT_reduce_keys, DIFFGRASP_OT_retarget, DIFFGRASP_OT_write_bone_map, DIFFGRASP_PT_panel)


def _with_settings(*owners) -> None:
    """The generation settings (diffgrasp_core/options.py: one definition for the API, the CLI,
    batch.py and here) as properties of the panel's settings and of the operator."""
    opts = core_bridge.options()
    for cls in owners:
        for name, kind, kw in opts.addon_properties():
            cls.__annotations__[name] = getattr(bpy.props, kind)(**kw)


def register():
    _with_settings(DiffGraspSettings, DIFFGRASP_OT_generate_grasp)
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.diffgrasp = PointerProperty(type=DiffGraspSettings)
    core_bridge.forget_dependency_status()  # checked again once per session (enabling counts)
    core_bridge.user_site(_site_packages())


def unregister():
    core_bridge.drop_user_site(_site_packages())
    del bpy.types.Scene.diffgrasp
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
