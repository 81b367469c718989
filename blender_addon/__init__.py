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
from bpy.props import (BoolProperty, EnumProperty, FloatVectorProperty, IntProperty, PointerProperty,
                       StringProperty)

from . import core_bridge, scene_io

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


HAND_ITEMS = [("AUTO", "Auto", "The model chooses, from where the object moves"),
              ("LEFT", "Left", "Grasp with the left hand: the body stands with the object on its left "
                               "(without a Start Empty)"),
              ("RIGHT", "Right", "Grasp with the right hand: the body stands with the object on its right "
                                 "(without a Start Empty)")]


class DiffGraspSettings(bpy.types.PropertyGroup):
    target: PointerProperty(name="Object", type=bpy.types.Object,
                            description="The animated object to grasp (default: the active object)")
    use_scene_range: BoolProperty(name="Object's animated range", default=True,
                                  description="Use the object's keyframed range (else the range below)")
    frame_start: IntProperty(name="Start", default=1)
    frame_end: IntProperty(name="End", default=120)
    body: EnumProperty(name="Body", items=[("FREE", "Free body", "The bundled CC0 SMPL-X-format body"),
                                           ("SMPLX", "SMPL-X files", "Your SMPL-X files (folder in the preferences)")])
    gender: EnumProperty(name="Gender", items=[("neutral", "Neutral", ""), ("male", "Male", ""), ("female", "Female", "")])
    shape: EnumProperty(name="Shape", update=_apply_shape,
                        items=[("AVERAGE", "Average", ""), ("TALL", "Tall", ""), ("SHORT", "Short", ""),
                               ("BROAD", "Broad", ""), ("SLIM", "Slim", ""), ("CUSTOM", "Custom", "The betas below")])
    betas: FloatVectorProperty(name="Betas", size=10, default=(0.0,) * 10, soft_min=-3, soft_max=3)
    start_empty: PointerProperty(name="Start", type=bpy.types.Object,
                                 description="Optional Empty: its location and heading (its -Y axis, Blender's "
                                             "front) pin where the body starts",
                                 poll=lambda self, ob: ob.type == "EMPTY")
    quality: EnumProperty(name="Quality", items=[("FAST", "Fast", "Respaced steps (default)"),
                                                 ("PAPER", "Paper (1000 steps)", "The authors' sampler: slow")])
    guide_gs: BoolProperty(name="Grasp stabilisation", default=True)
    guide_ho: BoolProperty(name="Hand-object", default=True)
    guide_feet: BoolProperty(name="Feet", default=True)
    lock_grasp: BoolProperty(name="Lock hands to the object", default=True,
                             description="Held hands move rigidly with the object (no sliding; the torso leans where the arm alone "
                                         "cannot reach); the fast sampler only")
    hand: EnumProperty(name="Hand", items=HAND_ITEMS)
    seed: IntProperty(name="Seed", default=0, min=0)
    candidates: IntProperty(name="Candidates", default=1, min=1, max=16,
                            description="Generate several and keep the most plausible (4: fewer dropped grasps, "
                                        "less penetration and sliding, about 3x the time)")
    replace: BoolProperty(name="Replace previous", default=False,
                          description="Replace the previously generated character instead of adding one")
    last_metrics: StringProperty(default="")


def _settings_dict(op) -> dict:
    keys = ("frame_start", "frame_end", "body", "gender", "quality", "guide_gs", "guide_ho", "guide_feet", "lock_grasp",
            "seed", "candidates", "replace", "hand")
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
    bl_options = {"REGISTER", "UNDO"}

    object_name: StringProperty(name="Object", description="Object to grasp (default: the active object)")
    frame_start: IntProperty(name="Start", default=-1,
                             description="First frame (unset, or Start and End both -1: the object's animated range)")
    frame_end: IntProperty(name="End", default=-1, description="Last frame (unset: the object's animated range)")
    body: EnumProperty(name="Body", items=[("FREE", "Free body", ""), ("SMPLX", "SMPL-X files", "")])
    gender: EnumProperty(name="Gender", items=[("neutral", "Neutral", ""), ("male", "Male", ""), ("female", "Female", "")])
    betas: FloatVectorProperty(name="Betas", size=10, default=(0.0,) * 10)
    start_empty: StringProperty(name="Start Empty", description="Name of an Empty pinning the start (optional)")
    quality: EnumProperty(name="Quality", items=[("FAST", "Fast", ""), ("PAPER", "Paper", "")])
    guide_gs: BoolProperty(name="Grasp stabilisation", default=True)
    guide_ho: BoolProperty(name="Hand-object", default=True)
    guide_feet: BoolProperty(name="Feet", default=True)
    lock_grasp: BoolProperty(name="Lock hands to the object", default=True)
    hand: EnumProperty(name="Hand", items=HAND_ITEMS)
    seed: IntProperty(name="Seed", default=0, min=0)
    candidates: IntProperty(name="Candidates", default=1, min=1, max=16)
    replace: BoolProperty(name="Replace previous", default=False)
    model: StringProperty(name="Model folder", default="", description="Empty: the bundled model")
    export_path: StringProperty(name="Export .npz", default="", subtype="FILE_PATH",
                                description="Also write the motion as an SMPL-X .npz (AMASS layout) here")

    _thread = None
    _timer = None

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
                raise scene_io.SceneError(f"start '{self.start_empty}' is not an Empty in this file")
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
        s = context.scene.diffgrasp
        target = s.target or context.active_object
        self.object_name = target.name if target else ""
        if s.use_scene_range:
            self.frame_start = self.frame_end = -1
        else:
            self.frame_start, self.frame_end = s.frame_start, s.frame_end
        for k in ("body", "gender", "quality", "guide_gs", "guide_ho", "guide_feet", "lock_grasp", "seed", "candidates",
                  "replace", "hand"):
            setattr(self, k, getattr(s, k))
        self.betas = s.betas
        self.start_empty = s.start_empty.name if s.start_empty else ""
        if bpy.app.background:
            return self.execute(context)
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
        self._thread.start()
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.2, window=context.window)
        wm.progress_begin(0, 100)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _finish(self, context):
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        context.workspace.status_text_set(None)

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
        status = core_bridge.dependency_status()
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


class DIFFGRASP_PT_panel(bpy.types.Panel):
    bl_label = "DiffGrasp"
    bl_idname = "DIFFGRASP_PT_panel"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "DiffGrasp"

    def draw(self, context):
        s = context.scene.diffgrasp
        lay = self.layout
        status = core_bridge.dependency_status()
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
        g = lay.column(heading="Guidance")
        g.prop(s, "guide_gs")
        g.prop(s, "guide_ho")
        g.prop(s, "guide_feet")
        g.prop(s, "lock_grasp")
        row = lay.row()
        row.prop(s, "seed")
        row.prop(s, "candidates")
        lay.prop(s, "replace")
        lay.operator(DIFFGRASP_OT_generate_grasp.bl_idname, icon="HAND")
        if s.last_metrics:
            import json

            box = lay.box()
            box.label(text="Last result")
            for k, v in json.loads(s.last_metrics).items():
                box.label(text=f"{k.replace('_', ' ')}: {v:.3g}")


classes = (DIFFGRASP_AP_preferences, DiffGraspSettings, DIFFGRASP_OT_generate_grasp,
           DIFFGRASP_OT_install_dependencies, DIFFGRASP_PT_panel)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.diffgrasp = PointerProperty(type=DiffGraspSettings)
    core_bridge.user_site(_site_packages())


def unregister():
    core_bridge.drop_user_site(_site_packages())
    del bpy.types.Scene.diffgrasp
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
