"""The clip format on disk (compact: object id + poses + body parameters; features are derived
by the data loader).

A dataset folder holds ``objects.json`` (object id -> mesh file, source, licence), the meshes,
``clips/<clip_id>.npz`` and optionally ``split.json`` ({"train": [...], "val": [...],
"test": [...]} of clip ids). One clip npz: ``object_id``, ``subject``, ``gender``, ``betas``
(10,), ``fps``, ``transl`` (T, 3), ``poses`` (T, 55, 3) axis-angle (SMPL-X joint order, world
z-up, smplx ``transl`` convention), ``obj_rot`` (T, 3, 3), ``obj_transl`` (T, 3), optional
``contact`` (T, 2) per hand (left, right).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from ..rotations import axis_angle_to_quaternion, matrix_to_quaternion, quaternion_to_axis_angle, quaternion_to_matrix, slerp

FORMAT_VERSION = 1


class DataError(ValueError):
    """A dataset folder or clip file is not usable; the message names it and what is wrong."""


@dataclass
class Clip:
    clip_id: str
    object_id: str
    subject: str
    gender: str
    betas: np.ndarray  # (10,)
    fps: float
    transl: np.ndarray  # (T, 3)
    poses: np.ndarray  # (T, 55, 3)
    obj_rot: np.ndarray  # (T, 3, 3)
    obj_transl: np.ndarray  # (T, 3)
    contact: np.ndarray | None = None  # (T, 2) bool
    extra: dict = field(default_factory=dict)

    @property
    def frames(self) -> int:
        return self.transl.shape[0]

    def save(self, path: str | Path) -> None:
        arrays = dict(object_id=np.array(self.object_id), subject=np.array(self.subject), gender=np.array(self.gender),
                      betas=self.betas.astype(np.float32), fps=np.array(self.fps, np.float32),
                      transl=self.transl.astype(np.float32), poses=self.poses.astype(np.float32),
                      obj_rot=self.obj_rot.astype(np.float32), obj_transl=self.obj_transl.astype(np.float32),
                      format_version=np.array(FORMAT_VERSION))
        if self.contact is not None:
            arrays["contact"] = self.contact.astype(np.uint8)
        for k, v in self.extra.items():
            arrays[f"extra_{k}"] = np.asarray(v)
        np.savez_compressed(path, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> "Clip":
        p = Path(path)
        try:
            with np.load(p, allow_pickle=False) as z:
                d = {k: z[k] for k in z.files}
        except Exception as e:
            raise DataError(f"{p}: not a readable clip file ({e})") from e
        need = ("object_id", "subject", "gender", "betas", "fps", "transl", "poses", "obj_rot", "obj_transl")
        missing = [k for k in need if k not in d]
        if missing:
            raise DataError(f"{p}: clip misses {', '.join(missing)}")
        T = d["transl"].shape[0]
        shapes = {"transl": (T, 3), "poses": (T, 55, 3), "obj_rot": (T, 3, 3), "obj_transl": (T, 3)}
        for k, s in shapes.items():
            if d[k].shape != s:
                raise DataError(f"{p}: {k} has shape {d[k].shape}, expected {s}")
        contact = d["contact"].astype(bool) if "contact" in d else None
        extra = {k[6:]: d[k] for k in d if k.startswith("extra_")}
        return cls(p.stem, str(d["object_id"]), str(d["subject"]), str(d["gender"]), d["betas"].astype(np.float32),
                   float(d["fps"]), d["transl"].astype(np.float32), d["poses"].astype(np.float32),
                   d["obj_rot"].astype(np.float32), d["obj_transl"].astype(np.float32), contact, extra)


def resample_clip(clip: Clip, fps: float = 15.0) -> Clip:
    """Resample to ``fps``: positions linearly, rotations by slerp, contacts by nearest frame."""
    if abs(clip.fps - fps) < 1e-6:
        return clip
    T = clip.frames
    duration = (T - 1) / clip.fps
    n = int(np.floor(duration * fps + 1e-6)) + 1
    t = np.arange(n) / fps * clip.fps  # fractional source frame
    i0 = np.clip(np.floor(t).astype(int), 0, T - 1)
    i1 = np.clip(i0 + 1, 0, T - 1)
    w = (t - i0).astype(np.float32)

    def lerp(a):
        ww = w.reshape((-1,) + (1,) * (a.ndim - 1))
        return a[i0] * (1 - ww) + a[i1] * ww

    def slerp_q(q):
        ww = torch.as_tensor(w).reshape((-1,) + (1,) * (q.ndim - 1))
        return slerp(q[i0], q[i1], ww)

    qp = axis_angle_to_quaternion(torch.as_tensor(clip.poses, dtype=torch.float64))
    poses = quaternion_to_axis_angle(slerp_q(qp)).numpy().astype(np.float32)
    qo = matrix_to_quaternion(torch.as_tensor(clip.obj_rot, dtype=torch.float64))
    obj_rot = quaternion_to_matrix(slerp_q(qo)).numpy().astype(np.float32)
    near = np.clip(np.round(t).astype(int), 0, T - 1)
    return replace(clip, fps=float(fps), transl=lerp(clip.transl), poses=poses, obj_rot=obj_rot,
                   obj_transl=lerp(clip.obj_transl), contact=None if clip.contact is None else clip.contact[near])


@dataclass
class DatasetIndex:
    root: Path
    objects: dict  # id -> {"file": relative path, ...}
    clips: dict  # id -> path
    split: dict  # split name -> list of clip ids

    def object_path(self, object_id: str) -> Path:
        if object_id not in self.objects:
            raise DataError(f"{self.root}: clip uses object {object_id!r}, which objects.json does not list")
        return self.root / self.objects[object_id]["file"]


def read_dataset(root: str | Path) -> DatasetIndex:
    r = Path(root)
    if not r.is_dir():
        raise DataError(f"dataset folder {r} does not exist")
    if not (r / "objects.json").is_file():
        raise DataError(f"{r}: no objects.json (a dataset folder holds objects.json, the meshes and clips/*.npz)")
    objects = json.loads((r / "objects.json").read_text())["objects"]
    clips = {p.stem: p for p in sorted((r / "clips").glob("*.npz"))}
    if not clips:
        raise DataError(f"{r}: no clips in {r / 'clips'}")
    if (r / "split.json").is_file():
        split = json.loads((r / "split.json").read_text())
        for name, ids in split.items():
            unknown = [i for i in ids if i not in clips]
            if unknown:
                raise DataError(f"{r}/split.json: split {name!r} names clips that do not exist: {unknown[:3]}")
    else:
        split = {"train": list(clips)}
    return DatasetIndex(r, objects, clips, split)


def write_objects_json(root: str | Path, objects: dict) -> None:
    Path(root, "objects.json").write_text(json.dumps({"version": FORMAT_VERSION, "objects": objects}, indent=1))
