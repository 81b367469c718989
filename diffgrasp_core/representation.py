"""Motion tensor layout, conditions, normalisation statistics, the canonical frame.

Motion x per frame (``MOTION_DIM`` = 339): root translation (3, smplx ``transl``), the 55 joint
rotations in 6D (330; joint 0 = global orientation), kappa (6: both wrists minus the object
centroid, left then right). Conditions per frame: W (12: object centroid 3, rotation 6D 6,
translation 3), V (BPS offsets, n_basis x 3); per clip: S_id (13: 10 betas + gender one-hot
neutral/male/female). World: z-up metres.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .body import smplx_format as fmt
from .rotations import matrix_to_rot6d, rot6d_to_matrix

NUM_JOINTS = fmt.NUM_JOINTS
TRANSL = slice(0, 3)
ROT = slice(3, 3 + 6 * NUM_JOINTS)
KAPPA = slice(3 + 6 * NUM_JOINTS, 3 + 6 * NUM_JOINTS + 6)
MOTION_DIM = KAPPA.stop
OBJ_DIM = 12
NUM_BETAS = 10
ID_DIM = NUM_BETAS + 3
GENDER_INDEX = {"neutral": 0, "male": 1, "female": 2}
WRISTS = (fmt.LEFT_WRIST, fmt.RIGHT_WRIST)


def pack_motion(transl: torch.Tensor, rotmats: torch.Tensor, kappa: torch.Tensor) -> torch.Tensor:
    """transl (..., 3), rotmats (..., 55, 3, 3), kappa (..., 2, 3) -> (..., MOTION_DIM)."""
    return torch.cat([transl, matrix_to_rot6d(rotmats).flatten(-2), kappa.flatten(-2)], -1)


def unpack_motion(x: torch.Tensor) -> dict[str, torch.Tensor]:
    """(..., MOTION_DIM) -> transl (..., 3), rot6d (..., 55, 6), rotmats (..., 55, 3, 3), kappa (..., 2, 3)."""
    rot6d = x[..., ROT].unflatten(-1, (NUM_JOINTS, 6))
    return {"transl": x[..., TRANSL], "rot6d": rot6d, "rotmats": rot6d_to_matrix(rot6d),
            "kappa": x[..., KAPPA].unflatten(-1, (2, 3))}


def object_condition(rotations: torch.Tensor, translations: torch.Tensor, centroid: torch.Tensor) -> torch.Tensor:
    """Object poses (..., 3, 3), (..., 3) and its object-frame centroid (3,) -> W (..., 12)."""
    c = (rotations @ centroid.to(rotations.dtype)[..., None])[..., 0] + translations
    return torch.cat([c, matrix_to_rot6d(rotations), translations], -1)


def split_object_condition(W: torch.Tensor) -> dict[str, torch.Tensor]:
    return {"centroid": W[..., 0:3], "rotmats": rot6d_to_matrix(W[..., 3:9]), "transl": W[..., 9:12]}


def identity_condition(betas, gender: str) -> torch.Tensor:
    """(10,) betas + gender name -> S_id (13,)."""
    g = str(gender).lower()
    if g not in GENDER_INDEX:
        raise ValueError(f"unknown gender {gender!r}: use one of {', '.join(GENDER_INDEX)}")
    b = torch.as_tensor(np.asarray(betas, dtype=np.float32)).reshape(-1)
    if b.numel() > NUM_BETAS:
        b = b[:NUM_BETAS]
    b = torch.cat([b, b.new_zeros(NUM_BETAS - b.numel())])
    onehot = torch.zeros(3)
    onehot[GENDER_INDEX[g]] = 1
    return torch.cat([b, onehot])


# --- normalisation ---
@dataclass
class NormStats:
    """Per-feature mean/std of the motion and object conditions, and one scale for the BPS
    offsets (their distribution is the same for every basis point up to position)."""
    motion_mean: torch.Tensor  # (MOTION_DIM,)
    motion_std: torch.Tensor
    obj_mean: torch.Tensor  # (OBJ_DIM,)
    obj_std: torch.Tensor
    bps_std: torch.Tensor  # () scalar

    EPS = 1e-3

    @classmethod
    def compute(cls, motions: torch.Tensor, objs: torch.Tensor, bps: torch.Tensor) -> "NormStats":
        """motions (N, MOTION_DIM), objs (N, OBJ_DIM), bps (M, 3) samples of BPS offsets."""
        return cls(motions.mean(0), motions.std(0).clamp_min(cls.EPS), objs.mean(0), objs.std(0).clamp_min(cls.EPS),
                   bps.float().pow(2).mean().sqrt().clamp_min(cls.EPS))

    def norm_motion(self, x):
        return (x - self.motion_mean) / self.motion_std

    def denorm_motion(self, x):
        return x * self.motion_std + self.motion_mean

    def norm_obj(self, w):
        return (w - self.obj_mean) / self.obj_std

    def norm_bps(self, v):
        return v / self.bps_std

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {k: getattr(self, k).detach().float().contiguous().cpu() for k in
                ("motion_mean", "motion_std", "obj_mean", "obj_std", "bps_std")}

    @classmethod
    def from_state_dict(cls, d: dict[str, torch.Tensor]) -> "NormStats":
        # the motion part's size is the network's output (MOTION_DIM, or a baseline stage's)
        dim = tuple(d["motion_mean"].shape) if "motion_mean" in d and d["motion_mean"].dim() == 1 else (MOTION_DIM,)
        want = {"motion_mean": dim, "motion_std": dim, "obj_mean": (OBJ_DIM,), "obj_std": (OBJ_DIM,), "bps_std": ()}
        for k, shape in want.items():
            if k not in d:
                raise ValueError(f"normalisation stats miss {k!r}")
            if tuple(d[k].shape) != shape:
                raise ValueError(f"normalisation stat {k!r} has shape {tuple(d[k].shape)}, expected {shape}")
        return cls(**{k: d[k] for k in want})

    def to(self, *args, **kwargs) -> "NormStats":
        return NormStats(**{k: v.to(*args, **kwargs) for k, v in self.state_dict().items()})

    def save(self, path: str | Path) -> None:
        from safetensors.torch import save_file

        save_file(self.state_dict(), str(path))

    @classmethod
    def load(cls, path: str | Path) -> "NormStats":
        from safetensors.torch import load_file

        return cls.from_state_dict(load_file(str(path)))


# --- canonical frame ---
def _rot_z(angle: float, dtype=torch.float32) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=dtype)


@dataclass(frozen=True)
class CanonicalFrame:
    """World -> canonical: p' = Rz(angle) (p - (ox, oy, 0)). Training clips are put in the
    frame where the first frame's pelvis is at x = y = 0 (the paper) and, our addition, the body
    faces -y (Blender's front view); ``inverse`` maps results back."""
    angle: float
    offset: tuple[float, float]

    @staticmethod
    def facing(global_orient0: torch.Tensor, pelvis0: torch.Tensor) -> "CanonicalFrame":
        """From the first frame's global orientation (3, 3) and world pelvis (3,)."""
        fwd = global_orient0[:, 2]  # the body's +z (its front) in the world
        heading = math.atan2(float(fwd[1]), float(fwd[0]))
        return CanonicalFrame(angle=-math.pi / 2 - heading, offset=(float(pelvis0[0]), float(pelvis0[1])))

    @staticmethod
    def placement(x: float, y: float, heading: float) -> "CanonicalFrame":
        """For a body to start at (x, y) facing the world direction ``heading`` (radians from +x)."""
        return CanonicalFrame(angle=-math.pi / 2 - heading, offset=(float(x), float(y)))

    def rot(self, dtype=torch.float32) -> torch.Tensor:
        return _rot_z(self.angle, dtype)

    def points(self, p: torch.Tensor) -> torch.Tensor:
        o = torch.tensor([self.offset[0], self.offset[1], 0.0], dtype=p.dtype, device=p.device)
        return (p - o) @ self.rot(p.dtype).to(p.device).T

    def rotations(self, R: torch.Tensor) -> torch.Tensor:
        return self.rot(R.dtype).to(R.device) @ R

    def body(self, global_orient: torch.Tensor, transl: torch.Tensor, pelvis_rest: torch.Tensor):
        """smplx-style body params: global_orient (..., 3, 3), transl (..., 3); pelvis_rest (3,)
        the rest pelvis joint of the body's betas (the orientation rotates about it)."""
        J0 = pelvis_rest.to(transl.dtype)
        return self.rotations(global_orient), self.points(transl + J0) - J0

    def inverse(self) -> "CanonicalFrame":
        # p = Rz(-a) p' + o  ==  Rz(-a) (p' - (-Rz(a) o))
        o = torch.tensor([self.offset[0], self.offset[1], 0.0], dtype=torch.float64)
        o2 = -(_rot_z(self.angle, torch.float64) @ o)
        return CanonicalFrame(angle=-self.angle, offset=(float(o2[0]), float(o2[1])))
