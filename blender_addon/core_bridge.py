# SPDX-License-Identifier: GPL-3.0-or-later
"""Between Blender and the core, on plain data (no bpy here): find the core (bundled in the
extension, or installed), turn operator settings into a ``GraspRequest``, and the core's
``GraspMotion`` into the arrays ``scene_io.build_character`` writes."""
from __future__ import annotations

import importlib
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


def drop_user_site(path: str | None) -> None:
    """Undo user_site (the add-on is disabled or removed)."""
    while path and path in sys.path:
        sys.path.remove(path)


def core():
    """The diffgrasp_core package: the copy bundled in the extension, else an installed one."""
    for mod in ("torch", "scipy", "trimesh", "igl", "safetensors"):
        what = "PyTorch" if mod == "torch" else mod
        try:
            importlib.import_module(mod)
        except ImportError as e:
            raise MissingDependencies(f"{what} is not installed in Blender's Python: use Install Dependencies in the "
                                      "DiffGrasp panel or the add-on preferences") from e
        except Exception as e:  # e.g. OSError where a binary library fails to load (Windows DLLs)
            raise MissingDependencies(f"{what} is installed but does not load ({type(e).__name__}: "
                                      f"{(str(e).splitlines() or [''])[0][:120]}): reinstall it with Install "
                                      "Dependencies") from e
    from types import SimpleNamespace

    name = f"{__package__}.diffgrasp_core" if (HERE / "diffgrasp_core" / "__init__.py").is_file() else "diffgrasp_core"
    try:
        mods = {k: importlib.import_module(f"{name}.{m}") for k, m in
                (("api", "api"), ("fmt", "body.smplx_format"), ("rotations", "rotations"), ("guidance", "guidance"),
                 ("body_model", "body.model"))}
    except ImportError as e:
        raise MissingDependencies(f"the DiffGrasp core could not be imported ({e}): reinstall the extension") from e
    return SimpleNamespace(**mods)


def dependency_status() -> str | None:
    """None when everything imports, else a one-line reason."""
    try:
        core()
        return None
    except MissingDependencies as e:
        return str(e)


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
    opts = {"guide_use_gs": bool(settings.get("guide_gs", True)), "guide_use_ho": bool(settings.get("guide_ho", True)),
            "guide_use_feet": bool(settings.get("guide_feet", True))}
    return api.GraspRequest(
        fps=float(track["fps"]), matrices=track["matrices"], first_frame=int(track["frames"][0]),
        vertices=track["vertices"], faces=track["faces"], betas=betas, name=track.get("name", "object"),
        gender=settings.get("gender", "neutral") if settings.get("body") == "SMPLX" else "neutral",
        body_model=body_folder(c, settings),
        model=settings.get("model") or None, start=start,
        sampler="paper" if settings.get("quality") == "PAPER" else "fast",
        guidance=any(opts.values()), samples=int(settings.get("candidates", 1)), seed=int(settings.get("seed", 0)),
        hand=str(settings.get("hand", "AUTO")).lower(),
        # the lock belongs to the fast sampler; "Paper" stays the authors' sampler (no lock)
        options={**opts, **({} if settings.get("quality") == "PAPER" else {"lock": bool(settings.get("lock_grasp", True))})})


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
