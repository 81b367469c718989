"""Evaluation on held-out clips: the paper's eight metrics against the ground truth, the
plausibility metrics and the sampling time, for a model and a sampler setting.

Each test clip becomes a request as a user would make it: the object's mesh and world poses at
the clip's rate, the subject's betas, and the body's true start (pelvis x, y and heading) pinned,
so that the comparison with the ground truth is about the motion, not the placement.
``simplify=k`` replaces the object's motion by k keyframes with slerp between (the paper's
simplified-input experiment). Everything is evaluated at the model's 15 Hz.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import torch

from .api import (GraspMotion, GraspRequest, cached_sdf, generate, get_body, get_model, interpolate_poses,
                  motion_geometry)
from .data.clips import Clip, read_dataset, resample_clip
from .geometry import load_object
from .metrics import MotionGeometry, paper_metrics, plausibility_metrics
from .naturalness import naturalness_metrics
from .rotations import axis_angle_to_matrix

PAPER_KEYS = ("hands_jpe", "mpjpe", "mpvpe", "foot_sliding", "collision_pct", "collision_depth", "contact_f1",
              "contact_dist")
PLAUS_KEYS = ("hand_penetration_mean_mm", "hand_penetration_p95_mm", "support_ratio", "in_grasp_sliding_mm_s",
              "foot_skating", "floor_penetration_mm", "body_object_penetration_mm", "jerk")


def test_clips(data: str | Path, split: str, n: int | None = None, seed: int = 0) -> list[Clip]:
    idx = read_dataset(data)
    ids = list(idx.split[split])
    if n is not None and n < len(ids):
        rng = np.random.default_rng(seed)
        ids = [ids[i] for i in sorted(rng.choice(len(ids), n, replace=False))]
    return [resample_clip(Clip.load(idx.clips[c]), 15.0) for c in ids]


def _start(clip: Clip, body) -> tuple[float, float, float]:
    R0 = axis_angle_to_matrix(torch.as_tensor(clip.poses[0, 0]))
    J0 = body.rest_joints(torch.as_tensor(clip.betas))[0].numpy()
    p = clip.transl[0] + J0
    fwd = R0[:, 2].numpy()
    return float(p[0]), float(p[1]), math.atan2(float(fwd[1]), float(fwd[0]))


def geometry_of(body, poses, transl, betas, geom, obj_rot, obj_transl, grid=None) -> MotionGeometry:
    """The metrics' MotionGeometry of a motion at 15 Hz (see api.motion_geometry)."""
    return motion_geometry(body, poses, transl, betas, geom, obj_rot, obj_transl, grid)


def score_clip(body, clip: Clip, geom, grid, poses, transl, betas, seconds: float, object_path=None) -> dict:
    """One method's motion (poses (T, 55, 3) axis-angle, transl (T, 3), betas) on a test clip at
    15 Hz: the paper's metrics against the clip, the plausibility metrics and the time. The
    prediction's hands are measured against the object path it was given (``object_path`` = (R, t),
    e.g. the simplified keyframed one; default the clip's), the ground truth's against its own."""
    R, t = object_path if object_path is not None else (clip.obj_rot, clip.obj_transl)
    pred = geometry_of(body, poses, transl, betas, geom, R, t, grid)
    true = geometry_of(body, clip.poses, clip.transl, clip.betas, geom, clip.obj_rot, clip.obj_transl, grid)
    row = paper_metrics(pred, true)
    rest = np.setdiff1d(np.arange(body.num_vertices), np.concatenate(pred.hand_ids))[::8]
    row.update(plausibility_metrics(pred, body_ids_no_hands=rest))
    row.update(naturalness_metrics(pred))
    row["seconds"] = seconds
    row["seconds_per_10s"] = seconds / (clip.frames / 15.0) * 10
    return row


def _mean(v) -> float:
    """The mean of the finite values (a metric is NaN where it does not apply, e.g. the mouth
    distance of a clip that never brings the object to the head); NaN if none."""
    v = np.asarray(v, float)
    return float(v[np.isfinite(v)].mean()) if np.isfinite(v).any() else float("nan")


def mean_rows(rows: list[dict]) -> dict:
    """Clip means, except the collision depth: pooled over every clip's colliding pairs."""
    out = {k: _mean([r[k] for r in rows]) for k in rows[0]} if rows else {}
    if rows and "collision_count" in rows[0]:
        n = sum(r["collision_count"] for r in rows)
        out["collision_count"] = float(n)
        out["collision_depth_total_cm"] = float(sum(r["collision_depth_total_cm"] for r in rows))
        out["collision_depth"] = out["collision_depth_total_cm"] / n if n else 0.0
    out["clips"] = len(rows)
    return out


def simplified_track(clip: Clip, keys: int) -> tuple[np.ndarray, np.ndarray]:
    """The object's motion as ``keys`` evenly spaced keyframes, slerp/lerp between."""
    T = clip.frames
    at = np.unique(np.linspace(0, T - 1, keys).round().astype(int))
    R, t = interpolate_poses(clip.obj_rot[at].astype(np.float64), clip.obj_transl[at].astype(np.float64),
                             at.astype(np.float64), np.arange(T, dtype=np.float64))
    return R, t


def evaluate(data: str | Path, split: str, model: str | None = None, n_clips: int | None = 12, sampler: str = "fast",
             guidance: bool = True, options: dict | None = None, simplify: int | None = None, seed: int = 0,
             samples: int = 1, betas: tuple | None = None, progress=None, method: str = "diffgrasp",
             clip_seed: int = 0, limit: int | None = None) -> dict:
    """Mean metrics over the split's clips (or a subset of ``n_clips``, drawn with ``clip_seed``:
    another seed gives another subset, e.g. for choosing between models; ``limit``: only the first
    ``limit`` of that subset, for slow samplers, so their clips are among the others'). ``betas``
    replaces the subjects' shapes (a differently proportioned body: then only the plausibility
    metrics mean something, the ground truth has another body)."""
    idx = read_dataset(data)
    clips = test_clips(data, split, n_clips, seed=clip_seed)[:limit]
    body = get_body(None, "neutral")
    if method == "diffgrasp":
        get_model(model)  # loaded before the clock starts: every clip's time is the generation's
    rows = []
    objects = {}
    for i, c in enumerate(clips):
        if c.object_id not in objects:
            objects[c.object_id] = load_object(idx.object_path(c.object_id), name=c.object_id)
        g = objects[c.object_id]
        R, t = (c.obj_rot, c.obj_transl) if simplify is None else simplified_track(c, simplify)
        M = np.tile(np.eye(4), (c.frames, 1, 1))
        M[:, :3, :3], M[:, :3, 3] = R, t
        req = GraspRequest(fps=15.0, matrices=M, mesh=g, model=model,
                           betas=tuple(float(b) for b in (c.betas if betas is None else betas)),
                           start=_start(c, body), sampler=sampler, guidance=guidance, options=dict(options or {}),
                           samples=samples, seed=seed + i, method=method)
        t0 = time.perf_counter()
        m: GraspMotion = generate(req)
        dt = time.perf_counter() - t0
        row = score_clip(body, c, g, cached_sdf(g), m.poses.reshape(-1, 55, 3), m.trans, m.betas, dt,
                         object_path=None if simplify is None else (R, t))
        rows.append(row)
        if progress:
            progress(i + 1, len(clips), row)
    return mean_rows(rows)


def ground_truth_plausibility(data: str | Path, split: str, n_clips: int | None = 12) -> dict:
    """The plausibility metrics of the test clips themselves (the generator's own quality)."""
    idx = read_dataset(data)
    body = get_body(None, "neutral")
    rows = []
    for c in test_clips(data, split, n_clips):
        g = load_object(idx.object_path(c.object_id), name=c.object_id)
        m = geometry_of(body, c.poses, c.transl, c.betas, g, c.obj_rot, c.obj_transl, cached_sdf(g))
        rest = np.setdiff1d(np.arange(body.num_vertices), np.concatenate(m.hand_ids))[::8]
        row = plausibility_metrics(m, body_ids_no_hands=rest)
        row.update(naturalness_metrics(m))
        rows.append(row)
    return {k: _mean([r[k] for r in rows]) for k in rows[0]}


def _canonical(clip: Clip, body):
    from .representation import CanonicalFrame

    R0 = axis_angle_to_matrix(torch.as_tensor(clip.poses[0, 0]))
    J0 = body.rest_joints(torch.as_tensor(clip.betas))[0]
    return CanonicalFrame.facing(R0, J0 + torch.as_tensor(clip.transl[0])), J0


def _object_feature(clip: Clip, body, geom, n: int = 16) -> np.ndarray:
    """The object centroid's path in the clip's canonical frame at n normalised times (n, 3)."""
    cf, _ = _canonical(clip, body)
    c = np.einsum("tij,j->ti", clip.obj_rot, geom.centroid) + clip.obj_transl
    at = np.linspace(0, clip.frames - 1, n)
    i0 = np.floor(at).astype(int)
    i1 = np.minimum(i0 + 1, clip.frames - 1)
    w = (at - i0)[:, None]
    p = c[i0] * (1 - w) + c[i1] * w
    return cf.points(torch.as_tensor(p, dtype=torch.float32)).numpy()


def retrieval_baseline(data: str | Path, split: str, n_clips: int | None = 12, progress=None) -> dict:
    """Nearest-neighbour retrieval: for each test clip, the training clip whose object path (in
    the body's canonical frame, at 16 normalised times, plus its duration) is closest; its body
    motion is time-warped to the test clip's length and placed at the test body's true start.
    Scored like ``evaluate`` (paper metrics against the ground truth + plausibility)."""
    from .representation import CanonicalFrame

    idx = read_dataset(data)
    body = get_body(None, "neutral")
    geoms = {}

    def geom(o):
        if o not in geoms:
            geoms[o] = load_object(idx.object_path(o), name=o)
        return geoms[o]

    train = [resample_clip(Clip.load(idx.clips[c]), 15.0) for c in idx.split["train"]]
    feats = np.stack([_object_feature(c, body, geom(c.object_id)).reshape(-1) for c in train])
    durs = np.array([c.frames for c in train], dtype=np.float64)
    rows = []
    for i, c in enumerate(test_clips(data, split, n_clips)):
        t0 = time.perf_counter()
        g = geom(c.object_id)
        f = _object_feature(c, body, g).reshape(-1)
        cost = np.linalg.norm(feats - f, axis=1) / np.sqrt(16) + 0.05 * np.abs(np.log(durs / c.frames))
        src = train[int(np.argmin(cost))]
        # time-warp the source motion to the test clip's length
        src_t = np.linspace(0, 1, src.frames)
        dst_t = np.linspace(0, 1, c.frames)
        rm = axis_angle_to_matrix(torch.as_tensor(src.poses, dtype=torch.float64)).numpy()
        Rw, tw = interpolate_poses(rm, src.transl.astype(np.float64), src_t, dst_t)
        # source canonical -> test world (the test body's true start)
        cf_src, J0s = _canonical(src, body)
        go, tr = cf_src.body(torch.as_tensor(Rw[:, 0], dtype=torch.float32), torch.as_tensor(tw, dtype=torch.float32), J0s)
        x, y, h = _start(c, body)
        J0 = body.rest_joints(torch.as_tensor(c.betas))[0]
        inv = CanonicalFrame.placement(x, y, h).inverse()
        go, tr = inv.body(go, tr + J0s - J0, J0)  # the test body's own rest pelvis
        poses = Rw.copy()
        poses[:, 0] = go.numpy()
        from .rotations import matrix_to_axis_angle

        aa = matrix_to_axis_angle(torch.as_tensor(poses)).numpy()
        dt = time.perf_counter() - t0
        row = score_clip(body, c, g, cached_sdf(g), aa, tr.numpy(), c.betas, dt)
        rows.append(row)
        if progress:
            progress(i + 1, n_clips, row)
    return mean_rows(rows)


def teacher_baseline(data: str | Path, split: str, n_clips: int | None = 12, seed: int = 1, progress=None) -> dict:
    """The generator as a method (data/teacher.py): each test clip's object trajectory, the test
    body and its true start, another random stream; scored like ``evaluate``."""
    from .data.teacher import teacher_motion

    idx = read_dataset(data)
    body = get_body(None, "neutral")
    rows = []
    clips = test_clips(data, split, n_clips)
    failed = 0
    for i, c in enumerate(clips):
        g = load_object(idx.object_path(c.object_id), name=c.object_id)
        grid = cached_sdf(g)
        t0 = time.perf_counter()
        try:
            out = teacher_motion(body, c.betas, g, grid, c.obj_rot, c.obj_transl, _start(c, body), seed=seed + i)
        except ValueError:
            failed += 1
            continue
        row = score_clip(body, c, g, grid, out["poses"], out["transl"], c.betas, time.perf_counter() - t0)
        rows.append(row)
        if progress:
            progress(i + 1, len(clips), row)
    return {**mean_rows(rows), "failed": failed}
