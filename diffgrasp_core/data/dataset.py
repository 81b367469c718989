"""Windowed training data: clips -> 30-frame windows in the canonical frame, with conditions.

Per window (all float32 torch tensors, un-normalised; the trainer normalises):
  motion (T, 339), obj (T, 12) W_t, bps (T, n_basis, 3) V_t, ident (13,) S_id, contact (T, 2),
  betas (10,), joints (T, 55, 3) true posed joints, object_index () into ``sdf_bank``.
BPS is computed here (worker processes), never stored. SDF grids are computed once per object
and cached on disk (``cache_dir``).
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import torch

from ..body.model import BodyModel, load_body_model
from ..geometry import ObjectGeometry, bps_encode, cached_sdf, grid_sdf, load_object, make_bps_basis
from ..representation import (WRISTS, CanonicalFrame, identity_condition, object_condition, pack_motion)
from ..rotations import axis_angle_to_matrix
from .clips import Clip, DataError, read_dataset, resample_clip

FPS = 15.0
DEFAULT_CACHE = Path(__file__).resolve().parents[2] / ".cache" / "diffgrasp"


def contact_labels(body: BodyModel, clip: Clip, geom: ObjectGeometry, threshold: float = 0.01,
                   chunk: int = 64) -> np.ndarray:
    """(T, 2) per hand: min signed distance of the hand's vertices to the object < threshold."""
    out = np.zeros((clip.frames, 2), bool)
    betas = torch.as_tensor(clip.betas)[None]
    for s in range(0, clip.frames, chunk):
        sl = slice(s, min(s + chunk, clip.frames))
        rm = axis_angle_to_matrix(torch.as_tensor(clip.poses[sl]))
        for h, name in enumerate(("left_hand", "right_hand")):
            with torch.no_grad():
                v = body(rm, betas, torch.as_tensor(clip.transl[sl]), vertices=name).vertices.numpy()
            local = np.einsum("tji,tvj->tvi", clip.obj_rot[sl], v - clip.obj_transl[sl, None])
            d = geom.exact_sdf(local.reshape(-1, 3)).reshape(v.shape[:2])
            out[sl, h] = d.min(1) < threshold
    return out


class WindowDataset(torch.utils.data.Dataset):
    def __init__(self, root: str | Path, split: str = "train", window: int = 30, stride: int = 15,
                 body: BodyModel | None = None, basis: np.ndarray | None = None, contact_threshold: float = 0.01,
                 sdf_resolution: int = 64, cache_dir: str | Path | None = None, canonical_facing: bool = True,
                 bps_cache: bool = False):
        self.index = read_dataset(root)
        if split not in self.index.split:
            raise DataError(f"{root}: no split {split!r} (has {', '.join(self.index.split)})")
        self.window, self.stride = window, stride
        self.body = body if body is not None else load_body_model()
        self.basis = make_bps_basis() if basis is None else np.asarray(basis, np.float32)
        self.canonical_facing = canonical_facing
        self.cache_dir = Path(cache_dir) if cache_dir else DEFAULT_CACHE
        self.clips = [resample_clip(Clip.load(self.index.clips[c]), FPS) for c in self.index.split[split]]
        self.object_ids = sorted({c.object_id for c in self.clips})
        self.objects = {o: load_object(self.index.object_path(o), name=o) for o in self.object_ids}
        for c in self.clips:
            if c.contact is None:
                c.contact = contact_labels(self.body, c, self.objects[c.object_id], contact_threshold)
        self.windows = [(i, s) for i, c in enumerate(self.clips) for s in range(0, c.frames - window + 1, stride)]
        if not self.windows:
            raise DataError(f"{root}: split {split!r} has no clip of at least {window} frames at {FPS:g} Hz")
        self._sdf_resolution = sdf_resolution
        self.bps_cache = bps_cache
        if bps_cache:
            key = hashlib.sha1(self.basis.tobytes() + str((window, canonical_facing, str(Path(root).resolve()))).encode()
                               + "".join(f"{c.clip_id}:{c.frames}:{float(c.obj_transl.sum()):.6f}" for c in self.clips).encode())
            self._bps_dir = self.cache_dir / "bps" / key.hexdigest()[:16]
            self._bps_dir.mkdir(parents=True, exist_ok=True)
        self._sdf_bank = None

    def __len__(self) -> int:
        return len(self.windows)

    @property
    def subjects(self) -> list[str]:
        return sorted({c.subject for c in self.clips})

    def sdf_bank(self):
        """(values (n_obj, R, R, R), lo (n_obj, 3), hi (n_obj, 3)), disk-cached per mesh."""
        if self._sdf_bank is None:
            grids = [cached_sdf(self.objects[o], self._sdf_resolution, self.cache_dir) for o in self.object_ids]
            vals, los, his = [g.values for g in grids], [g.lo for g in grids], [g.hi for g in grids]
            self._sdf_bank = (torch.stack(vals), torch.stack(los), torch.stack(his))
        return self._sdf_bank

    def _bps(self, ci: int, start: int, geom, orot, otr) -> np.ndarray:
        """BPS of one window (~30 ms to compute), cached on local disk as float16 when
        ``bps_cache`` is on (the canonical frame depends on the window's first frame, so the
        cache is per window). Never committed: 20k windows take ~3.7 GB."""
        if not self.bps_cache:
            return bps_encode(geom, self.basis, orot.numpy(), otr.numpy(), workers=1)
        f = self._bps_dir / f"{self.clips[ci].clip_id}_{start}.npy"
        if f.is_file():
            try:
                return np.load(f).astype(np.float32)
            except (ValueError, OSError):
                pass  # a partial file from an interrupted run: recompute
        bps = bps_encode(geom, self.basis, orot.numpy(), otr.numpy(), workers=1).astype(np.float16)
        tmp = f.with_suffix(f".{os.getpid()}.tmp.npy")
        np.save(tmp, bps)
        os.replace(tmp, f)
        return bps.astype(np.float32)  # the same values as a later cache hit

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        ci, s = self.windows[i]
        c = self.clips[ci]
        sl = slice(s, s + self.window)
        geom = self.objects[c.object_id]
        betas = torch.as_tensor(c.betas)
        rm = axis_angle_to_matrix(torch.as_tensor(c.poses[sl]))
        transl = torch.as_tensor(c.transl[sl])
        J0 = self.body.rest_joints(betas)[0]
        pelvis0 = J0 + transl[0]  # the pelvis joint in the world (smplx: orientation turns about it)
        cf = CanonicalFrame.facing(rm[0, 0], pelvis0)
        if not self.canonical_facing:
            cf = CanonicalFrame(0.0, cf.offset)
        go, tr = cf.body(rm[:, 0], transl, J0)
        rm = torch.cat([go[:, None], rm[:, 1:]], 1)
        orot = cf.rotations(torch.as_tensor(c.obj_rot[sl]))
        otr = cf.points(torch.as_tensor(c.obj_transl[sl]))
        W = object_condition(orot, otr, torch.as_tensor(geom.centroid, dtype=torch.float32))
        with torch.no_grad():
            joints = self.body(rm, betas, tr).joints
        kappa = joints[:, list(WRISTS)] - W[:, None, 0:3]
        bps = self._bps(ci, s, geom, orot, otr)
        return {
            "motion": pack_motion(tr, rm, kappa).float(),
            "obj": W.float(),
            "bps": torch.as_tensor(bps),
            "ident": identity_condition(c.betas, c.gender),
            "contact": torch.as_tensor(c.contact[sl].astype(np.float32)),
            "betas": betas.float(),
            "joints": joints.float(),
            "object_index": torch.tensor(self.object_ids.index(c.object_id)),
        }


def contact_statistics(ds: WindowDataset, max_clips: int = 300, every: int = 2, per_hand: int = 256,
                       touch: float = 0.005, seed: int = 0) -> dict:
    """What guidance needs to know about the data's grasps, measured on its clips (SDF grids):
    - ``hand_contact_rest`` (2, per_hand, 3): the hand vertices most often within ``touch`` of
      the object in contact frames (the paper's v_s), as rest positions relative to each wrist
      joint (so they map onto any body's hand);
    - ``wrist_threshold``: the wrist-joint-to-surface distance separating contact from
      non-contact frames best (max F1 against the contact labels), G_GS's contact test;
    - ``genders``: the genders the clips hold."""
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(ds.clips), size=min(max_clips, len(ds.clips)), replace=False)
    body = ds.body
    vals, los, his = ds.sdf_bank()
    J0 = body.rest_joints(torch.zeros(body.num_betas))
    hits = {0: 0, 1: 0}
    counts = {0: None, 1: None}
    wd, wc = [], []
    for ci in pick:
        c = ds.clips[int(ci)]
        sl = slice(0, c.frames, every)
        oi = ds.object_ids.index(c.object_id)
        rm = axis_angle_to_matrix(torch.as_tensor(c.poses[sl]))
        betas = torch.as_tensor(c.betas)[None]
        R, t = torch.as_tensor(c.obj_rot[sl]), torch.as_tensor(c.obj_transl[sl])

        def sdf(p):  # world points (F, K, 3) -> (F, K)
            local = torch.einsum("fji,fkj->fki", R, p - t[:, None])
            F, K, _ = local.shape
            return grid_sdf(vals[oi:oi + 1], los[oi:oi + 1], his[oi:oi + 1], local.reshape(1, -1, 3)).reshape(F, K)

        with torch.no_grad():
            out = body(rm, betas, torch.as_tensor(c.transl[sl]), vertices="hands")
            nl = len(body.vertex_set("left_hand"))
            d = sdf(out.vertices)
            dw = sdf(out.joints[:, list(WRISTS)])  # (F, 2)
        con = torch.as_tensor(c.contact[sl])
        for h, part in ((0, d[:, :nl]), (1, d[:, nl:])):
            m = con[:, h]
            if m.any():
                cnt = (part[m] < touch).float().sum(0)
                counts[h] = cnt if counts[h] is None else counts[h] + cnt
                hits[h] += int(m.sum())
        wd.append(dw.reshape(-1))
        wc.append(con.reshape(-1))
    wd, wc = torch.cat(wd).numpy(), torch.cat(wc).numpy().astype(bool)
    best = (0.0, 0.08)
    for thr in np.arange(0.01, 0.20, 0.0025):
        p = wd < thr
        tp, fp, fn = np.sum(p & wc), np.sum(p & ~wc), np.sum(~p & wc)
        f1 = 2 * tp / max(2 * tp + fp + fn, 1)
        if f1 > best[0]:
            best = (float(f1), float(thr))
    if counts[0] is None and counts[1] is None:
        raise DataError("contact statistics: no hand touches an object in the sampled clips")
    rest, top_rate = [None, None], [None, None]
    for h, name, wrist in ((0, "left_hand", 20), (1, "right_hand", 21)):
        if counts[h] is None:
            continue
        ids = body.vertex_set(name)
        rate = counts[h] / max(hits[h], 1)
        top = torch.argsort(rate, descending=True)[:per_hand]
        rest[h] = (body.v_template[ids[top]] - J0[wrist]).float()
        top_rate[h] = float(rate[top[-1]])
    for h in (0, 1):  # a hand the sample never used: the other hand's set, mirrored (x -> -x at rest)
        if rest[h] is None:
            rest[h] = rest[1 - h] * torch.tensor([-1.0, 1.0, 1.0])
    return {"hand_contact_rest": torch.stack(rest), "wrist_threshold": best[1], "wrist_f1": best[0],
            "genders": sorted({c.gender for c in ds.clips}), "top_rate": top_rate}
