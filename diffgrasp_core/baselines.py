"""The paper's baselines: OMOMO, OMOMO-V2 and OMOMO-V3 (Li, Wu and Liu, TOG 2023) in our framework.

OMOMO is two conditional diffusion models in series: stage 1 predicts both wrists' positions
from the object motion W and its BPS V; stage 2 predicts the body pose from W, V and those
positions. As the DiffGrasp paper re-trained them (appendix, "Implementation Details for
Baselines"): our condition embedding, no identity input, no contact-constraint post-processing.

A *task* is one stage: what it predicts (a slice of our motion tensor, or the wrist positions)
and which condition parts it reads. Each task is a DiffGraspNet with its own output size and
condition parts (``NetworkConfig.motion_dim`` / ``conditions``), trained by ``train`` with
``--task`` (L_diff only) and sampled by the same scheduler. A *method* is a chain of tasks:

  omomo     hands -> body           (the fingers keep the rest pose)
  omomo-v2  hands -> body_fingers   (finger rotations are extra outputs of stage 2)
  omomo-v3  hands -> body, fingers  (a third network predicts the fingers from W, V and the hands)

Stage 1 (``hands``) is the same network in all three, so four networks cover the three methods.
Stages after the first are trained on the true wrist positions (teacher forcing, as OMOMO) and
sampled on stage 1's output. A baseline folder holds one model folder per task.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from .body import smplx_format as fmt
from .checkpoint import CheckpointError, LoadedModel, load_model
from .representation import KAPPA, MOTION_DIM, ROT, TRANSL, WRISTS, unpack_motion
from .rotations import matrix_to_rot6d

BODY = tuple(range(22))  # pelvis .. wrists (SMPL-X body joints)
FINGERS = tuple(fmt.LEFT_HAND_JOINTS) + tuple(fmt.RIGHT_HAND_JOINTS)


def _rot_cols(joints) -> list[int]:
    return [ROT.start + 6 * j + k for j in joints for k in range(6)]


@dataclass(frozen=True)
class Task:
    name: str
    cols: tuple | None  # motion-tensor columns it predicts; None = the wrist positions (6)
    conditions: tuple

    @property
    def dim(self) -> int:
        return 6 if self.cols is None else len(self.cols)

    def target(self, item: dict) -> torch.Tensor:
        """A window (or batch) of the training data -> this task's un-normalised target (..., T, dim)."""
        if self.cols is None:
            return item["joints"][..., list(WRISTS), :].flatten(-2)
        return item["motion"][..., list(self.cols)]


TASKS = {
    "hands": Task("hands", None, ("obj", "bps")),
    "body": Task("body", tuple(range(TRANSL.start, TRANSL.stop)) + tuple(_rot_cols(BODY)), ("obj", "bps", "hands")),
    "body_fingers": Task("body_fingers", tuple(range(TRANSL.start, TRANSL.stop)) + tuple(_rot_cols(BODY + FINGERS)),
                         ("obj", "bps", "hands")),
    "fingers": Task("fingers", tuple(_rot_cols(FINGERS)), ("obj", "bps", "hands")),
}
METHODS = {"omomo": ("hands", "body"), "omomo-v2": ("hands", "body_fingers"), "omomo-v3": ("hands", "body", "fingers")}


def task_of(model: LoadedModel) -> str:
    return (model.config.get("train") or {}).get("task", "diffgrasp")


def norm_hands(h: torch.Tensor, stats) -> torch.Tensor:
    """Wrist positions (..., 6) normalised as positions in the canonical frame: with the object
    centroid's mean/std (the wrists are near the object when it matters)."""
    return (h - stats.obj_mean[0:3].repeat(2)) / stats.obj_std[0:3].repeat(2)


def load_baseline(folder: str | Path, method: str) -> dict[str, LoadedModel]:
    """The networks of ``method`` from a baseline folder (one sub-folder per task)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}: use diffgrasp or one of {', '.join(METHODS)}")
    f = Path(folder)
    out = {}
    for t in METHODS[method]:
        sub = f / t
        if not sub.is_dir():
            raise CheckpointError(f"baseline folder {f} has no '{t}' model for {method} (it needs "
                                  f"{', '.join(METHODS[method])}; train them with `train --task {t}`)")
        m = load_model(sub)
        if task_of(m) != t:
            raise CheckpointError(f"{sub} holds a '{task_of(m)}' model, not '{t}'")
        out[t] = m
    ref = out[METHODS[method][0]]
    for t, m in out.items():
        if m.net.cfg.frames != ref.net.cfg.frames or not torch.equal(m.basis, ref.basis):
            raise CheckpointError(f"{f}: the '{t}' model was trained with another window or BPS basis than "
                                  f"'{METHODS[method][0]}'")
    return out


def assemble(parts: dict[str, torch.Tensor], W: torch.Tensor, body, betas: torch.Tensor) -> torch.Tensor:
    """Stage outputs (un-normalised, (C, T, dim) each) -> our full motion tensor (C, T, MOTION_DIM):
    joints no stage predicts (fingers for plain OMOMO, jaw, eyes) keep the rest pose, and kappa
    is the skinned wrists relative to the object centroid (the wrists stage 1 predicted only
    condition stage 2, as in OMOMO)."""
    some = next(iter(parts.values()))
    C, T = some.shape[:2]
    x = torch.zeros(C, T, MOTION_DIM)
    x[..., ROT] = matrix_to_rot6d(torch.eye(3)).repeat(fmt.NUM_JOINTS)
    for name, v in parts.items():
        cols = TASKS[name].cols
        if cols is not None:
            x[..., list(cols)] = v
    u = unpack_motion(x)
    with torch.no_grad():
        jts = body(u["rotmats"], betas[:, None, :], u["transl"]).joints
    kappa = jts[:, :, list(WRISTS)] - W[..., None, 0:3]
    x[..., KAPPA] = kappa.flatten(-2)
    return x


def target_of_motion(name: str, x: torch.Tensor, W: torch.Tensor | None = None) -> torch.Tensor:
    """Our full motion tensor (..., T, MOTION_DIM) -> a task's values (the known frames of a long
    clip's next window). ``hands`` needs W: the wrists are the centroid + kappa."""
    t = TASKS[name]
    if t.cols is None:
        return (x[..., KAPPA].unflatten(-1, (2, 3)) + W[..., None, 0:3]).flatten(-2)
    return x[..., list(t.cols)]

