# SPDX-License-Identifier: GPL-3.0-or-later
"""Between Blender and the core, on plain data (no bpy here): find the core (bundled in the
extension, or installed), turn operator settings into a ``GraspRequest``, and the core's
``GraspMotion`` into the arrays ``scene_io.build_character`` writes."""
from __future__ import annotations

import importlib
import importlib.util
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


class MissingDependencies(ImportError):
    """torch (or the core) is not importable in this Blender's Python."""


def user_site(path: str | None) -> None:
    """Put the extension's own site-packages (where Install Dependencies puts torch) on sys.path."""
    if path and Path(path).is_dir() and path not in sys.path:
        sys.path.insert(0, path)
        forget_dependency_status()


def drop_user_site(path: str | None) -> None:
    """Undo user_site (the add-on is disabled or removed)."""
    while path and path in sys.path:
        sys.path.remove(path)
    forget_dependency_status()


def forget_dependency_status() -> None:
    """The next dependency_status() checks again (the add-on was enabled, a folder was added)."""
    global _status
    _status = _UNCHECKED


DEPENDENCIES = ("torch", "scipy", "trimesh", "igl", "safetensors")  # what the core imports beyond numpy
_UNCHECKED = object()
_status = _UNCHECKED  # dependency_status's answer, kept for the Blender session


def _core_name() -> str:
    return f"{__package__}.diffgrasp_core" if (HERE / "diffgrasp_core" / "__init__.py").is_file() else "diffgrasp_core"


def _missing(what: str) -> str:
    return (f"{what} is not installed in Blender's Python: use Install Dependencies in the DiffGrasp panel or the "
            "add-on preferences")


def options():
    """The core's generation settings (``options.py``: pure Python, importable before the core's
    dependencies are installed)."""
    return importlib.import_module(f"{_core_name()}.options")


def core():
    """The diffgrasp_core package: the copy bundled in the extension, else an installed one.
    Imports torch (about a second the first time): call it from operators, never from draw()."""
    global _status
    try:
        for mod in DEPENDENCIES:
            what = "PyTorch" if mod == "torch" else mod
            try:
                importlib.import_module(mod)
            except ImportError as e:
                raise MissingDependencies(_missing(what)) from e
            except Exception as e:  # e.g. OSError where a binary library fails to load (Windows DLLs)
                raise MissingDependencies(f"{what} is installed but does not load ({type(e).__name__}: "
                                          f"{(str(e).splitlines() or [''])[0][:120]}): reinstall it with Install "
                                          "Dependencies") from e
        from types import SimpleNamespace

        name = _core_name()
        try:
            mods = {k: importlib.import_module(f"{name}.{m}") for k, m in
                    (("api", "api"), ("fmt", "body.smplx_format"), ("rotations", "rotations"), ("guidance", "guidance"),
                     ("body_model", "body.model"), ("options", "options"))}
        except ImportError as e:
            raise MissingDependencies(f"the DiffGrasp core could not be imported ({e}): reinstall the extension") from e
    except MissingDependencies as e:
        _status = str(e)  # the panel shows the real failure (and Install Dependencies) from now on
        raise
    _status = None
    return SimpleNamespace(**mods)


def _findable(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):  # a missing parent package; a module without a spec
        return False


def dependency_status(refresh: bool = False, deep: bool = False) -> str | None:
    """None when the core's dependencies are there, else a one-line reason. Checked once per
    Blender session (panels call this on every redraw) and cheaply: ``find_spec`` locates the
    packages without importing them (torch alone takes about a second to import). ``refresh``
    checks again (after Install Dependencies); ``deep`` imports everything, as ``core()`` does,
    which also catches a package that is there but does not load."""
    global _status
    if refresh:
        importlib.invalidate_caches()  # packages written into a folder already on sys.path
        _status = _UNCHECKED
    if deep:
        try:
            core()
        except MissingDependencies:
            pass
        return _status
    if _status is _UNCHECKED:
        missing = [m for m in DEPENDENCIES if not _findable(m)]
        if missing:
            _status = _missing("PyTorch" if missing[0] == "torch" else missing[0])
        elif not _findable(_core_name()):
            _status = "the DiffGrasp core is missing from the extension: reinstall the extension"
        else:
            _status = None
    return _status


def body_folder(c, settings: dict) -> str | None:
    """The body the settings name: "SMPLX" -> the preferences' folder; "FREE" -> the bundled free
    body explicitly (not $DIFFGRASP_SMPLX_DIR, which only sets the default where nothing is chosen)."""
    if settings.get("body") == "SMPLX":
        return settings.get("smplx_dir") or None
    return str(c.body_model.BUNDLED_BODY_DIR)


def make_request(c, track: dict, settings: dict):
    """track: scene_io.read_object's arrays; settings: the operator's properties as a dict."""
    api = c.api
    betas = tuple(float(b) for b in settings.get("betas", ()))
    start = settings.get("start")
    chosen = c.options.from_addon(settings)  # the generation settings (options.SETTINGS) by their add-on names
    chosen["guidance"] = any(chosen.get(k, True) for k in ("guide_gs", "guide_ho", "guide_feet"))
    if chosen.get("sampler") == "paper":
        chosen["lock"] = None  # the lock belongs to the fast sampler; "Paper" stays the authors' sampler (no lock)
    if not chosen.get("max_duration"):
        chosen["max_duration"] = None
    return api.GraspRequest(
        fps=float(track["fps"]), matrices=track["matrices"], first_frame=int(track["frames"][0]),
        vertices=track["vertices"], faces=track["faces"], betas=betas, name=track.get("name", "object"),
        gender=settings.get("gender", "neutral") if settings.get("body") == "SMPLX" else "neutral",
        body_model=body_folder(c, settings),
        model=settings.get("model") or None, start=start, **chosen)


def character_data(c, motion, body_model_dir: str | None, gender: str) -> dict:
    """The arrays for scene_io.build_character from a GraspMotion."""
    import numpy as np
    import torch

    fmt = c.fmt
    body = c.api.get_body(body_model_dir, gender)
    betas = torch.as_tensor(motion.betas, dtype=torch.float32)
    with torch.no_grad():
        J = body.rest_joints(betas).numpy().astype(np.float64)
        V = (body.v_template + torch.einsum("vck,k->vc", body.shapedirs, betas)).numpy().astype(np.float64)
    R = c.rotations.axis_angle_to_matrix(torch.as_tensor(motion.poses.reshape(-1, 55, 3), dtype=torch.float64)).numpy()
    return {"joint_names": list(fmt.JOINT_NAMES), "parents": list(fmt.PARENTS), "rest_joints": J,
            "rest_vertices": V, "faces": body.faces.numpy().astype(np.int64),
            "weights": body.weights.numpy().astype(np.float64), "frames": np.asarray(motion.frames),
            "fps": motion.fps, "pelvis": motion.trans + J[0], "rotations": R,
            "contact": np.asarray(motion.contact, dtype=np.float64),
            "metrics_json": json.dumps(motion.metrics)}
