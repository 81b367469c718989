"""The public API: ``GraspRequest`` -> ``generate(request, progress=, cancel=)`` -> ``GraspMotion``.

Flow: validate the request -> object poses at the request's frames -> resampled to 15 Hz
(positions linearly, rotations by slerp) -> placement (pinned, or chosen from the object's path)
-> guided sampling (windows for long clips; several candidates ranked by plausibility) ->
back to the request's frames -> SMPL-X parameters, contacts, metrics, timings.

World: metres, z-up, floor z = 0. The object mesh is in the object's local frame; a pose maps a
local point p to ``R p + t``. Errors are ``RequestError`` with a one-line message saying what is
wrong and what to do.
"""
from __future__ import annotations

import json
import math
import numbers
import os
import threading
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from .body import smplx_format as fmt
from .body.model import BodyModel, BodyModelError, load_body_model
from .checkpoint import CheckpointError, LoadedModel, load_model
from .geometry import GeometryError, ObjectGeometry, SDFGrid, cached_sdf, load_object, object_from_arrays
from .files import input_problem, npz_bytes, write_atomic
from .guidance import check_cancel
from .metrics import HELD_RATIO_OK, moving_frames
from .representation import CanonicalFrame, GENDER_INDEX
from .options import MAX_SEED, GenerationSettings, SettingError, config_overrides
from .options import check as check_settings
from .resources import shared
from .rotations import matrix_to_axis_angle, matrix_to_quaternion, quaternion_to_matrix, slerp
from . import grasp_lock
from .sampling import FPS, SAMPLERS, BaselineSampler, Sampler, SamplerConfig, Scene, quick_scores

DEFAULT_MODEL = shared("models", "diffgrasp_small")
DEFAULT_BASELINES = shared("models", "baselines")  # OMOMO, -V2, -V3 (one folder per stage network)
MAX_EXTENT, MIN_EXTENT = 2.0, 0.01  # m
REACH = 1.0  # m: farthest horizontal pelvis-to-object distance a standing body can grasp
STAND_OFF = 0.5  # m: pelvis-to-object distance at the first grasp (the training data's)
# m: the object's offset from the body's midline where it first moves for a chosen hand: the
# synthetic data grasp with the nearer hand beyond 6 cm (either within), objects within 22 cm
HAND_SIDE = 0.14
HANDS = ("auto", "left", "right")
OTHER_HAND_SHARE = 0.2  # a chosen hand's candidate may touch with the other hand in at most this share of frames


class RequestError(ValueError):
    """A request cannot be generated; the message says what was wrong and what to do."""


@dataclass
class GraspRequest(GenerationSettings):
    """What to generate for. Give the object as ``mesh`` (an ObjectGeometry) or ``mesh_path``
    (a mesh file) or ``vertices``/``faces`` arrays, in its local frame, metres. Give its motion
    as dense ``matrices`` (T, 4, 4) world poses, one per frame from ``first_frame``, or
    ``keyframes`` [{"frame", "location", "rotation_quaternion" (w, x, y, z)}] (location linear,
    rotation slerp between keys). The generation settings (seed, samples, sampler, hand, ...) are
    the keyword-only fields of ``options.SETTINGS``."""
    fps: float
    matrices: np.ndarray | None = None
    keyframes: list | None = None
    first_frame: int = 0
    mesh: ObjectGeometry | None = None
    mesh_path: str | None = None
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None
    betas: tuple = ()
    gender: str = "neutral"
    body_model: str | None = None  # folder with SMPLX_*.npz; None = the bundled free body
    model: str | None = None  # model folder; None = the bundled model
    start: tuple | None = None  # (x, y, heading radians from +x) pins the pelvis' start
    name: str = "object"  # for messages
    # experts: further SamplerConfig fields by name (guide_* for its GuidanceConfig's), over the settings
    options: dict = field(default_factory=dict)
    method: str = "diffgrasp"  # or a baseline: omomo, omomo-v2, omomo-v3 (``model`` = its folder)


@dataclass
class GraspMotion:
    """SMPL-X parameters per output frame (the request's frames), smplx conventions."""
    fps: float
    frames: np.ndarray  # (T,) the request's frame numbers
    trans: np.ndarray  # (T, 3)
    poses: np.ndarray  # (T, 165) axis-angle, SMPL-X joint order
    betas: np.ndarray  # (10,)
    gender: str
    contact: np.ndarray  # (T, 2) bool, left, right
    object_poses: np.ndarray  # (T, 4, 4)
    body_model: str
    seed: int
    metrics: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    score: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    alternatives: list = field(default_factory=list)  # the other candidates, best first

    def arrays(self) -> dict:
        return {"trans": self.trans.astype(np.float32), "poses": self.poses.astype(np.float32),
                "betas": self.betas.astype(np.float32), "gender": np.array(self.gender),
                "mocap_frame_rate": np.array(self.fps, np.float64), "contact": self.contact.astype(np.uint8),
                "object_poses": self.object_poses.astype(np.float32), "frames": self.frames.astype(np.int64),
                "body_model": np.array(self.body_model), "seed": np.array(self.seed),
                "metrics_json": np.array(json.dumps(self.metrics))}

    def save(self, path: str | Path) -> Path:
        """Write the .npz atomically (a temporary file renamed on success; on failure the path
        is left as it was and the error names it)."""
        return write_atomic(path, npz_bytes(self.arrays()))


def load_motion_npz(path: str | Path) -> dict:
    problem = input_problem(path)
    if problem:
        raise RequestError(f"motion file {path} {problem}")
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except Exception as e:
        raise RequestError(f"{path}: not a readable motion .npz ({e})") from e
    for k in ("trans", "poses", "betas"):
        if k not in d:
            raise RequestError(f"{path}: has no {k!r} array (not a SMPL-X motion file)")
    return d


# --- motion input ---
def read_motion_json(path: str | Path) -> dict:
    """MOTION.json -> {"fps", "matrices" or "keyframes"} (validated later)."""
    p = Path(path)
    problem = input_problem(p)
    if problem:
        raise RequestError(f"motion file {p} {problem}")
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise RequestError(f"motion file {p} cannot be read ({getattr(e, 'strerror', None) or e})") from e
    try:
        d = json.loads(text)
    except ValueError as e:
        raise RequestError(f"{p}: not valid JSON ({e})") from e
    if not isinstance(d, dict) or "fps" not in d or not ({"keyframes", "matrices"} & set(d)):
        raise RequestError(f"{p}: expected {{\"fps\": F, \"keyframes\": [...]}} or {{\"fps\": F, \"matrices\": [...]}}")
    unknown = set(d) - {"fps", "keyframes", "matrices", "first_frame", "comment"}
    if unknown:
        raise RequestError(f"{p}: unknown key(s) {', '.join(sorted(unknown))}")
    ff = d.get("first_frame", 0)
    if isinstance(ff, bool) or not isinstance(ff, (int, float)) or not math.isfinite(ff) or ff != int(ff):
        raise RequestError(f"{p}: first_frame must be a whole frame number, got {ff!r}")
    return d


def interpolate_poses(rot: np.ndarray, transl: np.ndarray, src_t: np.ndarray, dst_t: np.ndarray):
    """Rigid poses at times src_t (increasing) -> at dst_t: positions linearly, rotations by
    slerp; clamped at the ends. rot (N, ..., 3, 3), transl (N, ..., 3)."""
    i1 = np.clip(np.searchsorted(src_t, dst_t, side="right"), 1, len(src_t) - 1)
    i0 = i1 - 1
    span = np.maximum(src_t[i1] - src_t[i0], 1e-12)
    w = np.clip((dst_t - src_t[i0]) / span, 0, 1)
    if len(src_t) == 1:
        i0 = i1 = np.zeros_like(i0)
        w = np.zeros_like(w)
    q = matrix_to_quaternion(torch.as_tensor(rot, dtype=torch.float64))
    ws = torch.as_tensor(w).reshape((-1,) + (1,) * (q.ndim - 1))
    R = quaternion_to_matrix(slerp(q[i0], q[i1], ws)).numpy()
    wt = w.reshape((-1,) + (1,) * (transl.ndim - 1))
    return R, transl[i0] * (1 - wt) + transl[i1] * wt


def _finite(a, what: str) -> np.ndarray:
    try:
        arr = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise RequestError(f"{what}: not numbers ({e})") from e
    if not np.isfinite(arr).all():
        raise RequestError(f"{what} contains NaN or infinity")
    return arr


def object_track(req: GraspRequest) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The object's poses at every request frame: (frames (T,), R (T, 3, 3), t (T, 3))."""
    fps = req.fps.item() if isinstance(req.fps, np.ndarray) and req.fps.ndim == 0 else req.fps  # e.g. an .npz field
    if isinstance(fps, bool) or not isinstance(fps, numbers.Real) or not math.isfinite(fps) or fps <= 0:
        raise RequestError(f"fps must be a positive number, got {fps!r}")
    if fps > MAX_FPS:
        raise RequestError(f"fps {fps:g} is more than {MAX_FPS:g}: resample the motion to a usual rate (24-120 fps; "
                           "the network runs at 15 Hz and the result is interpolated to the motion's frames)")
    if (req.matrices is None) == (req.keyframes is None):
        raise RequestError("give the object's motion as either matrices or keyframes (exactly one)")
    if req.matrices is not None:
        M = _finite(req.matrices, "matrices")
        if M.ndim != 3 or M.shape[1:] != (4, 4):
            raise RequestError(f"matrices must be a list of 4x4 matrices, got shape {M.shape}")
        if len(M) < 2:
            raise RequestError("the motion needs at least two frames")
        R, t = M[:, :3, :3], M[:, :3, 3]
        bad_row = np.abs(M[:, 3] - [0, 0, 0, 1]).max(1) > 1e-6
        err = np.abs(np.einsum("tji,tjk->tik", R, R) - np.eye(3)).max((1, 2))
        det = np.linalg.det(R)
        bad = bad_row | (err > 1e-3) | (det < 0)
        if bad.any():
            i = int(np.argmax(bad))
            what = ("its last row is not (0, 0, 0, 1)" if bad_row[i] else
                    "it is degenerate (zero scale)" if abs(det[i]) < 1e-9 else
                    "it mirrors (negative determinant)" if det[i] < 0 else
                    f"it scales or shears (|R^T R - I| = {err[i]:.3g}); bake the object's scale into the mesh")
            raise RequestError(f"matrix {i} is not a rigid pose: {what}")
        # re-orthonormalise tiny drift
        U, _, Vt = np.linalg.svd(R)
        R = U @ Vt
        frames = req.first_frame + np.arange(len(M))
        return frames, R, t
    keys = req.keyframes
    if not isinstance(keys, (list, tuple)):
        raise RequestError(f'keyframes must be a list of {{"frame", "location", "rotation_quaternion"}} dicts, '
                           f"got {type(keys).__name__}")
    if len(keys) < 2:
        raise RequestError(f"need at least two keyframes, got {len(keys)}")
    fr, loc, quat = [], [], []
    for i, k in enumerate(keys):
        if not isinstance(k, dict) or not {"frame", "location", "rotation_quaternion"} <= set(k):
            raise RequestError(f"keyframe {i} needs 'frame', 'location' and 'rotation_quaternion' (w, x, y, z)")
        fr.append(_finite(k["frame"], f"keyframe {i} frame"))
        loc.append(_finite(k["location"], f"keyframe {i} location").reshape(-1))
        quat.append(_finite(k["rotation_quaternion"], f"keyframe {i} rotation_quaternion").reshape(-1))
        if loc[-1].shape != (3,) or quat[-1].shape != (4,):
            raise RequestError(f"keyframe {i}: location needs 3 numbers and rotation_quaternion 4 (w, x, y, z)")
        if np.linalg.norm(quat[-1]) < 1e-8:
            raise RequestError(f"keyframe {i}: rotation_quaternion is zero")
    fr = np.array(fr, dtype=np.float64).reshape(-1)
    if np.any(np.diff(fr) <= 0):
        i = int(np.argmax(np.diff(fr) <= 0)) + 1
        raise RequestError(f"keyframe frames must increase: keyframe {i} has frame {fr[i]:g} after {fr[i - 1]:g}")
    q = np.array(quat)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    Rk = quaternion_to_matrix(torch.as_tensor(q)).numpy()
    frames = np.arange(int(math.ceil(fr[0] - 1e-9)), int(math.floor(fr[-1] + 1e-9)) + 1)
    if len(frames) < 2:
        raise RequestError(f"the keyframes (frames {fr[0]:g} to {fr[-1]:g}) span fewer than two whole frames: "
                           "the motion needs at least two")
    R, t = interpolate_poses(Rk, np.array(loc), fr, frames.astype(np.float64))
    return frames, R, t


def lowest_point(g: ObjectGeometry, R: np.ndarray, t: np.ndarray) -> tuple[float, int]:
    """The lowest world z the object reaches over the poses, and the first frame index there
    (from the convex hull of its surface points, frames in chunks)."""
    from scipy.spatial import ConvexHull, QhullError

    pts = g.surface_points
    try:
        pts = pts[ConvexHull(pts).vertices]
    except (QhullError, ValueError):  # flat or degenerate: all points
        pass
    zs = np.concatenate([np.einsum("tj,nj->tn", R[s:s + 4096, 2], pts).min(1) + t[s:s + 4096, 2]
                         for s in range(0, len(R), 4096)])
    i = int(np.argmin(zs))
    return float(zs[i]), i


def _moving_mask(R: np.ndarray, t: np.ndarray, tol_m: float = 1e-3, tol_rad: float = 0.01) -> np.ndarray:
    """(T,) frames whose pose differs from the first by more than the tolerances."""
    dp = np.linalg.norm(t - t[0], axis=1)
    cosang = (np.einsum("tij,ij->t", R, R[0]) - 1) / 2
    ang = np.arccos(np.clip(cosang, -1, 1))
    return (dp > tol_m) | (ang > tol_rad)


def choose_placement(R: np.ndarray, t: np.ndarray, centroid: np.ndarray, lateral: float = 0.0
                     ) -> tuple[float, float, float]:
    """(x, y, heading) for the pelvis: STAND_OFF in front of the object where it first moves,
    facing it, from the heading (of 72) that keeps the rest of the path most reachable (within
    0.6 m, at least 0.1 m in front) and, among those, most centred before the body. ``lateral``
    (m, + = the body's left) puts the object that far to one side of the body's midline where it
    first moves: the side decides which hand the model grasps with (HAND_SIDE)."""
    c = np.einsum("tij,j->ti", R, centroid) + t
    step = np.r_[0, np.linalg.norm(np.diff(c, axis=0), axis=1)]
    moving = step > 1e-4
    first = int(np.argmax(moving)) - 1 if moving.any() else 0
    o = c[max(first, 0), :2]
    path = c[moving | (np.arange(len(c)) == max(first, 0)), :2]
    best = None
    for th in np.linspace(-np.pi, np.pi, 72, endpoint=False):
        f = np.array([math.cos(th), math.sin(th)])
        left = np.array([-f[1], f[0]])
        p = o - STAND_OFF * f - lateral * left
        rel = path - p
        r = np.linalg.norm(rel, axis=1)
        fwd = rel @ f
        side = rel @ left  # lateral offset: ties go to the heading that keeps the path centred (on its side)
        cost = float(np.sum(np.maximum(r - 0.6, 0) ** 2) + np.sum(np.maximum(0.1 - fwd, 0) ** 2)
                     + 0.01 * np.mean((side - lateral) ** 2))
        if best is None or cost < best[0] - 1e-9:
            best = (cost, float(p[0]), float(p[1]), float(th))
    return best[1], best[2], best[3]


# --- body-side helpers ---
def hand_subsets(body: BodyModel, model: LoadedModel, per_hand: int = 256) -> dict:
    """G_HO's vertex subset v_s per hand for this body: the model's contact-rate vertices (stored
    as rest positions relative to each wrist), mapped to this body's nearest hand vertices; a
    regular subsample of the hand when the model has none."""
    from scipy.spatial import cKDTree

    out = {}
    rest = model.extra.get("hand_contact_rest") if hasattr(model, "extra") else None
    J0 = body.rest_joints(torch.zeros(body.num_betas))
    V0 = body.v_template
    for h, name, wrist in ((0, "left_hand", 20), (1, "right_hand", 21)):
        ids = body.vertex_set(name)
        if rest is None:
            out[h] = ids[:: max(1, len(ids) // per_hand)]
            continue
        pts = (V0[ids] - J0[wrist]).numpy()
        _, nn = cKDTree(pts).query(rest[h].numpy())
        out[h] = torch.unique(ids[torch.as_tensor(nn)])
    return out


_MODELS: dict = {}
_BODIES: dict = {}


def get_model(path: str | Path | None = None) -> LoadedModel:
    p = Path(path) if path else DEFAULT_MODEL
    key = str(p.resolve())
    if key not in _MODELS:
        try:
            _MODELS[key] = load_model(p)
        except CheckpointError as e:
            hint = "" if path else " (the bundled model is missing: reinstall, or pass a model folder)"
            raise RequestError(f"{e}{hint}") from e
    return _MODELS[key]


def get_baseline(path: str | Path | None, method: str) -> dict:
    from .baselines import load_baseline

    p = Path(path) if path else DEFAULT_BASELINES
    key = (str(p.resolve()), method)
    if key not in _MODELS:
        try:
            _MODELS[key] = load_baseline(p, method)
        except CheckpointError as e:
            hint = "" if path else " (the baselines are not in this install: train them, see docs/EVALUATION.md)"
            raise RequestError(f"{e}{hint}") from e
    return _MODELS[key]


def get_body(folder: str | None, gender: str) -> BodyModel:
    key = (str(folder), gender)
    if key not in _BODIES:
        try:
            _BODIES[key] = load_body_model(folder, gender=gender)
        except (BodyModelError, OSError, ValueError) as e:
            raise RequestError(f"body model: {e}") from e
    return _BODIES[key]


def _object_geometry(req: GraspRequest, check=None) -> ObjectGeometry:
    try:
        if req.mesh is not None:
            g = req.mesh
        elif req.mesh_path is not None:
            g = load_object(req.mesh_path, check=check)
        elif req.vertices is not None and req.faces is not None:
            g = object_from_arrays(req.vertices, req.faces, name=req.name, check=check)
        else:
            raise RequestError("no object mesh given (mesh, mesh_path or vertices + faces)")
    except GeometryError as e:
        raise RequestError(str(e)) from e
    ext = g.extent
    if ext > MAX_EXTENT:
        raise RequestError(f"the object is {ext:.2f} m across, more than {MAX_EXTENT:g} m: is the mesh in "
                           "centimetres or millimetres? Scale it to metres")
    if ext < MIN_EXTENT:
        raise RequestError(f"the object is {ext * 1000:.1f} mm across, less than {MIN_EXTENT * 100:g} cm: is the mesh "
                           "scaled down (e.g. metres read as kilometres)? Scale it to metres")
    return g


MAX_BETA = 5.0  # shape coefficients are in standard deviations of the body's shape space
MAX_FPS = 1000.0  # beyond this a motion is refused (resample it): the network runs at 15 Hz
MIN_DURATION = 0.5  # s: shorter motions leave no time to reach and hold
MAX_DURATION = 900.0  # s: longer motions are refused unless the request raises its max_duration
MAX_FRAMES = 100_000  # output frames: more are refused (a lower rate, or a shorter clip)
OUT_CHUNK = 4096  # output frames converted at once
SECONDS_PER_CLIP_SECOND = 1.05  # compute per second of motion, one candidate, fast sampler, 2-core CPU (1 and 3 min measured)
BODY_THROUGH_MM = 30.0  # a result whose object passes deeper than this through the body is warned about
FLOOR_TOL = 0.03  # m: the object may dip this far below the floor (z = 0) before it is refused


def _is_int(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, (bool, np.bool_))


def _is_path(v) -> bool:
    return isinstance(v, (str, os.PathLike))


def _numbers(v, what: str, n: int | None = None) -> np.ndarray:
    """A flat array of finite numbers (a list, tuple or array; not a string, not a lone number)."""
    if isinstance(v, (str, bytes, dict)) or np.ndim(v) == 0:
        raise RequestError(f"{what} must be a list of numbers, got {type(v).__name__} {v!r:.40}")
    a = _finite(v, what).reshape(-1)
    if n is not None and len(a) != n:
        raise RequestError(f"{what} needs {n} numbers, got {len(a)}")
    return a


def check_fields(req: GraspRequest) -> None:
    """Each field of the request of its type (the message names the field, what it must be and
    what it got); the values themselves are checked where they are used."""
    def bad(field_, must):
        v = getattr(req, field_)
        raise RequestError(f"{field_} must be {must}, got {type(v).__name__} {v!r:.60}")

    try:
        check_settings(req)
    except SettingError as e:
        raise RequestError(str(e)) from e
    if not _is_int(req.first_frame):
        bad("first_frame", "a whole frame number")
    for name in ("gender", "name", "method"):
        if not isinstance(getattr(req, name), str):
            bad(name, "a string")
    for name in ("mesh_path", "body_model", "model"):
        if getattr(req, name) is not None and not _is_path(getattr(req, name)):
            bad(name, "a path (a string) or None")
    if req.mesh is not None and not isinstance(req.mesh, ObjectGeometry):
        bad("mesh", "an ObjectGeometry (or give mesh_path, or vertices and faces)")
    if req.keyframes is not None and not isinstance(req.keyframes, (list, tuple)):
        bad("keyframes", 'a list of {"frame", "location", "rotation_quaternion"} dicts')
    if req.options is not None and not isinstance(req.options, dict):
        bad("options", "a dict of sampler settings")
    if req.betas is not None and not (isinstance(req.betas, (list, tuple)) or isinstance(req.betas, np.ndarray)):
        bad("betas", "a list of up to 10 numbers")
    if req.start is not None:
        _numbers(req.start, "start (x, y, heading radians from +x)", 3)
    if req.faces is not None:
        f = np.asarray(req.faces) if not isinstance(req.faces, (str, bytes)) else None
        if f is None or f.dtype.kind not in "iuf" or (f.dtype.kind == "f" and not np.all(np.isfinite(f) & (f == np.round(f)))):
            bad("faces", "whole vertex indices (F, 3)")


def sampler_config(req: GraspRequest, model: LoadedModel | None = None) -> SamplerConfig:
    """The request's sampler: a preset, the model's measured contact threshold, the options."""
    try:
        check_settings(req)
    except SettingError as e:
        raise RequestError(str(e)) from e
    cfg = SAMPLERS[req.sampler.lower()]
    kw = {}
    thr = ((model.config.get("guidance") or {}).get("contact_threshold") if model is not None else None)
    if thr is not None:
        kw["guide_contact_threshold"] = float(thr)
    if req.options is not None and not isinstance(req.options, dict):
        raise RequestError(f"options must be a dict of sampler settings, got {type(req.options).__name__}")
    for k, v in config_overrides(req).items():  # the settings that tune the sampler
        kw["guide_" + k[6:] if k.startswith("guide.") else k] = v
    kw.update(req.options or {})
    if req.steps is not None:
        kw["steps"] = req.steps
    if "steps" in kw:  # the same check for steps given directly or as an option
        s = kw["steps"]
        if isinstance(s, bool) or not isinstance(s, numbers.Integral) or not 1 <= int(s) <= 1000:
            raise RequestError(f"steps must be an integer in 1..1000, got {s!r}")
        kw["steps"] = int(s)
    optional = {f.name for f in fields(cfg) if "None" in str(f.type)}  # None switches these off
    for k, v in kw.items():  # a value of the option's own type ("no" is not False)
        if v is None and k in optional:
            continue
        default = getattr(cfg.guide, k[6:], None) if k.startswith("guide_") and k != "guide_at" else getattr(cfg, k, None)
        if isinstance(default, bool) and not isinstance(v, (bool, np.bool_)):
            raise RequestError(f"option {k} must be True or False, got {v!r}")
        if isinstance(default, numbers.Real) and not isinstance(default, bool) and (
                isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Real)):
            raise RequestError(f"option {k} must be a number, got {v!r}")
    kw["guidance"] = bool(req.guidance) and kw.get("guidance", True)
    try:
        return cfg.replace(**kw)
    except TypeError as e:
        raise RequestError(f"unknown sampler option: {e}") from e


def generate(req: GraspRequest, progress=None, cancel: threading.Event | None = None) -> GraspMotion:
    """Generate a whole-body grasp motion for the request. ``progress(fraction, stage)`` is
    called as work proceeds; setting ``cancel`` raises ``Cancelled`` within a second. Works
    from inside a caller's ``torch.no_grad()`` or ``torch.inference_mode()`` (guidance and the
    grasp lock need gradients: they are switched back on here)."""
    with torch.inference_mode(False), torch.enable_grad():
        return _generate(req, progress, cancel)


@dataclass
class Prepared:
    """A validated request, before any model is loaded: the object's track at the request's
    frames and at 15 Hz, its geometry (about a recentred origin where needed), the body's shape,
    the placement and the warnings so far."""
    frames: np.ndarray  # (T,) request frame numbers
    R: np.ndarray  # (T, 3, 3) object rotations at the request's frames
    t: np.ndarray  # (T, 3)
    times: np.ndarray  # (T,) seconds from the first frame
    t15: np.ndarray  # (L,) the sampler's times
    R15: np.ndarray  # (L, 3, 3)
    tr15: np.ndarray  # (L, 3)
    geom: ObjectGeometry
    origin_shift: np.ndarray | None
    betas: np.ndarray  # (10,)
    gender: str
    hand: str
    placement: tuple  # (x, y, heading)
    warnings: list
    walk: object = None  # locomotion.CarrierPath where the body walks with the object, else None


def prepare(req: GraspRequest, cancel=None) -> Prepared:
    """Every check of the request that needs no model (RequestError, one line, on the first
    problem), and what follows from it: tracks, geometry, shape, placement. ``cancel``: as
    ``generate``'s (checked while a dense mesh is loaded and simplified)."""
    check_fields(req)
    sampler_config(req)  # option errors before any work
    hand = _hand(req.hand)
    from .baselines import METHODS

    if req.method != "diffgrasp" and req.method not in METHODS:
        raise RequestError(f"unknown method {req.method!r}: use diffgrasp or one of {', '.join(METHODS)}")
    gender = req.gender.lower()
    if gender not in GENDER_INDEX:
        raise RequestError(f"unknown gender {req.gender!r}: use neutral, male or female")
    betas = np.zeros(10, np.float32)
    b = _finite(req.betas, "betas").reshape(-1) if req.betas is not None and len(req.betas) else np.zeros(0)
    if len(b) > 10:
        raise RequestError(f"at most 10 betas, got {len(b)}")
    if len(b) and np.abs(b).max() > MAX_BETA:
        i = int(np.argmax(np.abs(b)))
        raise RequestError(f"betas[{i}] = {b[i]:g} is outside the body's shape range (-{MAX_BETA:g}..{MAX_BETA:g} "
                           "standard deviations; -3..3 covers almost every adult)")
    betas[: len(b)] = b
    frames, R, t = object_track(req)
    times = (frames - frames[0]) / req.fps
    duration = float(times[-1])
    if duration < MIN_DURATION:
        raise RequestError(f"the motion lasts {duration:.3g} s ({len(frames)} frames at {req.fps:g} fps), less than "
                           f"{MIN_DURATION:g} s: too short to reach for and hold an object (is the fps right?)")
    limit = MAX_DURATION if req.max_duration is None else req.max_duration
    if duration > limit:
        est = duration * SECONDS_PER_CLIP_SECOND * req.samples / 60
        raise RequestError(f"the motion lasts {duration / 60:.1f} min, more than the limit of {limit / 60:g} min (it "
                           f"would take about {est:.0f} min on a 2-core CPU): split it, or raise the limit "
                           "(Longest motion in the Blender panel; max_duration in seconds in Python, --max-duration "
                           "in the CLI)")
    if len(frames) > MAX_FRAMES:
        raise RequestError(f"the motion has {len(frames):,} frames, more than {MAX_FRAMES:,}: give it at a lower rate "
                           f"({req.fps:g} fps now; the network runs at 15 Hz), or split the clip")
    g, R, t, origin_shift = _recentred(_object_geometry(req, check=lambda: check_cancel(cancel)), R, t)
    if not _moving_mask(R, t).any():
        raise RequestError("the object never moves in this clip: there is nothing to grasp "
                           "(animate it, e.g. lift it, over the frame range)")
    low, low_frame = lowest_point(g, R, t)
    if low < -FLOOR_TOL:
        raise RequestError(f"the object goes {-low * 100:.1f} cm below the floor (z = 0) at frame {frames[low_frame]}: "
                           "the body stands on z = 0, so move the object's path up (or the scene so its floor is at 0)")
    warnings = []
    if g.simplified_from:
        warnings.append(f"the mesh has {g.simplified_from:,} triangles: a copy simplified to {len(g.faces):,} is used "
                        "for its distance field and the metrics (the object itself is unchanged)")
    # 15 Hz
    L = int(math.floor(duration * FPS + 1e-6)) + 1
    t15 = np.arange(L) / FPS
    if t15[-1] < duration - 1e-6:
        t15 = np.r_[t15, duration]
    R15, tr15 = interpolate_poses(R, t, times, t15)
    centroid = g.centroid
    if req.start is not None:
        x, y, heading = (float(v) for v in _numbers(req.start, "start (x, y, heading radians from +x)", 3))
    else:
        x, y, heading = choose_placement(R15, tr15, centroid,
                                         lateral={"auto": 0.0, "left": HAND_SIDE, "right": -HAND_SIDE}[hand])
    c = np.einsum("tij,j->ti", R15, centroid) + tr15
    mv15 = _moving_mask(R15, tr15)
    dist = np.linalg.norm(c[:, :2] - [x, y], axis=1)
    far = float(dist[mv15].max()) if mv15.any() else float(dist.max())
    walk = None
    if far > REACH:
        walk, (x, y, heading) = _walking_path(req, t15, R15, tr15, centroid, c, mv15, hand)
    return Prepared(frames, R, t, times, t15, R15, tr15, g, origin_shift, betas, gender, hand, (x, y, heading),
                    warnings, walk)


def _walking_path(req: GraspRequest, t15, R15, tr15, centroid, c, mv15, hand):
    """The object goes farther than a standing body reaches: the body walks with it
    (``locomotion``). Returns (path, start placement); RequestError where no walking person could
    follow (too fast, or a pinned start out of reach of where the object is first taken)."""
    from . import locomotion

    speed, at = locomotion.sustained_speed(t15, c)
    if speed > locomotion.MAX_SPEED:
        raise RequestError(f"the object travels at {speed:.1f} m/s for {locomotion.SUSTAIN_S:g} s from {at:.1f} s "
                           f"into the clip: faster than a person carrying it walks (at most ~{locomotion.MAX_SPEED:g} "
                           "m/s); slow its path (more frames between its keys), or check the scene's scale")
    f0 = int(np.argmax(mv15)) if mv15.any() else 0
    d0 = np.linalg.norm(c[:, :2] - c[f0, :2], axis=1)
    beyond = np.flatnonzero((d0 > locomotion.WALK_START_M + 0.2) & (np.arange(len(c)) > f0))
    k = int(beyond[0]) if len(beyond) else len(c)  # the part of the path before the walk
    if req.start is not None:
        x, y, heading = (float(v) for v in _numbers(req.start, "start (x, y, heading radians from +x)", 3))
        near = float(np.linalg.norm(c[f0, :2] - [x, y]))
        if near > REACH:
            raise RequestError(f"the object is first taken {near:.2f} m from the body's start (pelvis at {x:.2f}, "
                               f"{y:.2f}), farther than any reach (~{REACH:g} m): pin a start near where the object "
                               "first moves (--start X,Y,HEADING; in Blender, a Start Empty)")
    else:
        x, y, heading = choose_placement(R15[:k], tr15[:k], centroid,
                                         lateral={"auto": 0.0, "left": HAND_SIDE, "right": -HAND_SIDE}[hand])
    path = locomotion.carrier_path(t15, c, (x, y, heading))
    Rf, o = path.frame(t15)
    cc = np.einsum("tji,tj->ti", Rf, c - o)
    lag = np.linalg.norm(cc[:, :2] - [x, y], axis=1)
    worst = int(np.argmax(np.where(mv15, lag, 0)))
    if lag[worst] > REACH:
        raise RequestError(f"a walking body cannot keep the object within reach: {lag[worst]:.2f} m from the pelvis "
                           f"at {t15[worst]:.1f} s (the object's path turns or speeds up faster than a person "
                           "carrying it can follow); smooth its path, or split the clip")
    return path, (x, y, heading)


def _generate(req: GraspRequest, progress=None, cancel: threading.Event | None = None) -> GraspMotion:
    t_start = time.perf_counter()
    timings: dict = {}

    def report(frac, stage):
        if progress is not None:
            progress(float(frac), stage)

    report(0.0, "preparing")
    p = prepare(req, cancel=cancel)
    frames, R, t, times, t15, R15, tr15 = p.frames, p.R, p.t, p.times, p.t15, p.R15, p.tr15
    g, origin_shift, betas, gender, hand = p.geom, p.origin_shift, p.betas, p.gender, p.hand
    x, y, heading = p.placement
    warnings = list(p.warnings)
    baseline, model, cfg, body, ident_gender = _load(req, gender, warnings)
    walk = p.walk
    R_world, t_world = R, t
    if walk is not None:  # everything up to the world's motion in the frame that walks with the body
        from . import locomotion

        locomotion.plan_walk(walk, body, betas)
        R15, tr15 = walk.to_carrier(R15, tr15, t15)
        R, t = walk.to_carrier(R, t, times)
        warnings.append(f"the object travels {walk.object_travel_m:.1f} m: the body walks with it "
                        f"({walk.travel_m:.1f} m, {len(walk.steps)} steps)")
    check_cancel(cancel)
    timings["prepare"] = time.perf_counter() - t_start
    t1 = time.perf_counter()
    report(0.02, "object distance field")
    sdf = cached_sdf(g, cancel=lambda: check_cancel(cancel))
    timings["sdf"] = time.perf_counter() - t1
    scene = Scene(geom=g, sdf=sdf, obj_rot=torch.as_tensor(R15, dtype=torch.float32),
                  obj_transl=torch.as_tensor(tr15, dtype=torch.float32), body=body,
                  betas=torch.as_tensor(betas), ident_gender=ident_gender,
                  start=CanonicalFrame.placement(x, y, heading), hand_ids=hand_subsets(body, model))
    sampler = Sampler(model, cfg) if baseline is None else BaselineSampler(baseline, cfg)
    seeds = [req.seed + i for i in range(req.samples)]
    t1 = time.perf_counter()
    res = sampler.sample(scene, seeds, progress=lambda f, s: report(0.05 + 0.85 * f, s), cancel=cancel)
    timings.update({f"sample_{k}": v for k, v in res.timings.items()})
    timings["sample"] = time.perf_counter() - t1
    plans = _post_process(scene, res, cfg, report, timings, cancel) if baseline is None else [None] * len(seeds)
    report(0.9, "ranking")
    t1 = time.perf_counter()
    scores = quick_scores(scene, res, cancel)
    order, missed = rank_candidates(scores, hand)
    timings["rank"] = time.perf_counter() - t1
    motions = []
    for rank, i in enumerate(order):
        check_cancel(cancel)
        m = _to_request_frames(res, i, scene, t15, times, frames, req.fps, R, t, betas, gender, body, plans[i],
                               lean=cfg.lock_lean, cancel=cancel)
        m.seed, m.score = seeds[i], scores[i]
        m.warnings = list(warnings) + m.warnings
        motions.append(m)
    if walk is not None:
        report(0.92, "walking")
        t1 = time.perf_counter()
        _walk_to_world(motions, walk, body, betas, times, R_world, t_world, sdf, cancel)
        timings["walk"] = time.perf_counter() - t1
    report(0.93, "metrics")
    t1 = time.perf_counter()
    best = motions[0]
    best.metrics = motion_metrics(body, best, g, sdf, every=max(1, int(round(req.fps / FPS))), cancel=cancel)
    timings["metrics"] = time.perf_counter() - t1
    _result_warnings(best, req, hand, missed, len(seeds))
    if origin_shift is not None:  # back to the user's own object frame
        for m in motions:
            m.object_poses = m.object_poses.copy()
            m.object_poses[:, :3, 3] -= m.object_poses[:, :3, :3] @ origin_shift
    timings["total"] = time.perf_counter() - t_start
    best.timings = timings
    best.alternatives = motions[1:]
    report(1.0, "done")
    return best


def _load(req: GraspRequest, gender: str, warnings: list):
    """The model (or a baseline's stage networks), the sampler's settings and the body; the
    gender the model's identity input takes (warned about where it is not the body's)."""
    baseline = get_baseline(req.model, req.method) if req.method != "diffgrasp" else None
    model = get_model(req.model) if baseline is None else next(iter(baseline.values()))
    cfg = sampler_config(req, model)
    body = get_body(req.body_model, gender)
    trained_genders = model.config.get("genders", ["neutral"])
    ident_gender = gender if gender in trained_genders else "neutral"
    if ident_gender != gender and baseline is None:
        warnings.append(f"the model was trained on {', '.join(trained_genders)} bodies only: its identity input "
                        f"is set to neutral (the {gender} body is still used for skinning and guidance)")
    return baseline, model, cfg, body, ident_gender


def _post_process(scene: Scene, res, cfg: SamplerConfig, report, timings: dict, cancel) -> list:
    """The steps after sampling, in order, each where its setting has it on: the reach from a
    stance, the grasp lock (with the finger closure, the upright trunk and the mouth), the gaze,
    the planted feet. Returns each candidate's lock plan (None without the lock). A new step is
    added to this table."""
    from .posture import look_pass, plant_pass, reach_pass

    plans = [None] * res.transl.shape[0]

    def lock(scene, res, cancel):
        plans[:] = grasp_lock.lock_result(scene, res, cancel, settle_gap=cfg.lock_settle, support=cfg.lock_support,
                                          lean=cfg.lock_lean, close_fingers=cfg.lock_close, upright=cfg.upright)

    steps = (("reach in", "reach", cfg.reach_in, reach_pass),
             ("grasp lock", "lock", cfg.lock and cfg.guidance, lock),
             ("gaze", "look", cfg.look, look_pass),
             ("feet", "plant", cfg.plant, plant_pass))
    for label, key, on, step in steps:
        if on:
            report(0.9, label)
            t1 = time.perf_counter()
            step(scene, res, cancel)
            timings[key] = time.perf_counter() - t1
    return plans


def _walk_to_world(motions: list, walk, body, betas, times, R_world, t_world, sdf, cancel) -> None:
    """Motions made in the frame that walks with the body, back in the world: the legs step, the
    free arm swings, the head looks ahead (``walking``), the object's own poses."""
    from . import walking

    J0 = body.rest_joints(torch.as_tensor(betas, dtype=body.v_template.dtype)[None])[0, 0].double().numpy()
    for m in motions:
        check_cancel(cancel)
        poses, m.trans = walk.body_to_world(m.poses.reshape(len(times), -1, 3), m.trans, J0, times)
        poses, _ = walking.walk_legs(body, betas, poses, m.trans, walk, times)
        poses, _ = walking.walk_upper(body, betas, poses, m.trans, walk, times, R_world, t_world, sdf)
        m.poses = poses.reshape(len(times), -1)
        m.object_poses[:, :3, :3], m.object_poses[:, :3, 3] = R_world, t_world


def _result_warnings(best: GraspMotion, req: GraspRequest, hand: str, missed: bool, n: int) -> None:
    """Warnings on the returned motion from its metrics: the chosen hand not holding, hands that
    touch without holding, no hand holding, the object through the body."""
    if missed:
        how = (f"the start is pinned, so the body is not moved: pin it with the object on the body's {hand} "
               "side, or try more candidates (samples)" if req.start is not None
               else "try more candidates (samples) or another seed")
        best.warnings.append(f"the {hand} hand was asked for, but no candidate of {n} holds the object with "
                             f"it alone in most of the frames where it moves or is lifted (it holds too little, or "
                             f"the other hand also holds in more than {OTHER_HAND_SHARE:.0%} of them): {how}")
    hold = best.metrics.get("hold_ratio", 1.0)
    sup = best.metrics.get("support_ratio", 1.0)
    if hold < HELD_RATIO_OK and sup >= 0.9:
        best.warnings.append(f"the hands touch the object but do not hold it (no opposing grip and no palm under it) "
                             f"in {100 * (1 - hold):.0f}% of the frames where it moves or is lifted: try another "
                             "seed, or more candidates (samples; the best-ranked is returned)")
    if sup < 0.9:
        best.warnings.append(f"no hand holds the object in {100 * (1 - sup):.0f}% of the frames where it moves or is "
                             "lifted: try another seed, or more candidates (samples; the best-ranked is returned)")
    through = best.metrics.get("body_object_penetration_max_mm", 0.0)
    if through > BODY_THROUGH_MM:
        best.warnings.append(f"the object passes up to {through:.0f} mm through the body (not the hands): its path "
                             "goes where the body stands or the object is too large to hold clear of it; move the "
                             "path away from the body, or pin a start (start / --start) farther from it")


def _recentred(g: ObjectGeometry, R: np.ndarray, t: np.ndarray):
    """A mesh whose origin lies far outside it (common in Blender after applying transforms, or
    for imported meshes) is re-expressed about its base centre (the training objects' origin:
    bounding-box centre in x, y, its lowest z), with the poses moved to match, so the network's
    object input (which includes the origin's position) stays in the range it was trained on.
    The world motion of the mesh is unchanged. Returns (geometry, R, t, shift or None)."""
    import dataclasses

    lo, hi = g.vertices.min(0), g.vertices.max(0)
    margin = max(0.02, 0.25 * float((hi - lo).max()))
    if np.all(lo - margin <= 0.0) and np.all(hi + margin >= 0.0):
        return g, R, t, None
    c0 = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    g2 = dataclasses.replace(g, vertices=g.vertices - c0, surface_points=g.surface_points - c0,
                             centroid=g.centroid - c0, _tree=None, _sdf=None, _aabb=None)
    return g2, R, t + R @ c0, c0


def _hand(hand) -> str:
    """The hand choice, lower case; RequestError for anything but HANDS."""
    h = str(hand).lower()
    if h not in HANDS:
        raise RequestError(f"unknown hand {hand!r}: use auto (the model chooses), left or right")
    return h


def rank_candidates(scores: list[dict], hand: str = "auto") -> tuple[list[int], bool]:
    """Candidate indices best first by quick_scores' score, those that hold (held ratio of the hold
    measure at least HELD_RATIO_OK) before those that do not; for hand "left"/"right", those that
    hold with that hand alone come first (in at least half of the frames to hold, the other hand
    in at most OTHER_HAND_SHARE of them: no hand-over). Also says whether the best misses the
    choice. A candidate without frames to hold (shares None) follows any choice."""
    hand = _hand(hand)
    # a candidate that does not hold (the hold measure) never ranks before one that does
    loose = [sc.get("hold_ratio", 1.0) < HELD_RATIO_OK for sc in scores]
    if hand == "auto":
        return sorted(range(len(scores)), key=lambda i: (loose[i], scores[i]["score"])), False
    mine, other = ("held_left", "held_right") if hand == "left" else ("held_right", "held_left")

    def follows(sc):
        if sc[mine] is None:
            return True
        return sc[mine] >= 0.5 and sc[mine] > sc[other] and sc[other] <= OTHER_HAND_SHARE

    wrong = [not follows(sc) for sc in scores]
    order = sorted(range(len(scores)), key=lambda i: (wrong[i], loose[i], scores[i]["score"]))
    return order, wrong[order[0]]


def _to_request_frames(res, i, scene, t15, times, frames, fps, R, t, betas, gender, body, plan=None,
                       lean: bool = True, cancel: threading.Event | None = None) -> GraspMotion:
    """Candidate i at 15 Hz -> the request's frames (positions linearly, rotations slerp); with
    a grasp-lock plan, the held hands are locked again at the request's own frames (exact there)."""
    rm = res.rotmats[i].numpy().astype(np.float64)  # (L, 55, 3, 3)
    tr = res.transl[i].numpy().astype(np.float64)
    Rm = np.empty((len(times), *rm.shape[1:]))
    trm = np.empty((len(times), 3))
    for s in range(0, len(times), OUT_CHUNK):  # in parts: the temporaries stay small for dense motions
        check_cancel(cancel)
        Rm[s:s + OUT_CHUNK], trm[s:s + OUT_CHUNK] = interpolate_poses(rm, tr, t15, times[s:s + OUT_CHUNK])
    notes = []
    if plan is not None:
        lp_req = plan.at(t15, times).held_only()  # the held frames pinned exactly; ramps as locked at 15 Hz
        Rm_t, rep = grasp_lock.lock(body, torch.as_tensor(betas), torch.as_tensor(Rm), torch.as_tensor(trm),
                                    torch.as_tensor(R), torch.as_tensor(t), scene.sdf, lp_req, lean=lean,
                                    surface_points=scene.geom.surface_points, cancel=cancel)
        Rm = Rm_t.numpy()
        # only where the object moves does a loose hand show (the approach to a resting object may
        # be let go of without harm)
        moving = moving_frames(np.asarray(R), np.asarray(t))
        for h, name in ((0, "left"), (1, "right")):
            n = int((rep["released"][:, h] & moving).sum())
            if n:
                held = int(((lp_req.weight[:, h] > 0) & moving).sum())  # as planned, before letting go
                notes.append(f"the {name} hand cannot reach where the object goes in {n} of the {held} frames it holds "
                             "the moving object, and follows it loosely there: a start closer to the object's path "
                             "may help")
    poses = np.concatenate([matrix_to_axis_angle(torch.as_tensor(Rm[s:s + OUT_CHUNK])).numpy().reshape(-1, 165)
                            for s in range(0, len(times), OUT_CHUNK)])
    # contact per frame from the 15 Hz result (hand within 1 cm of the surface), nearest frame
    ids = {h: body.vertex_set(n) for h, n in ((0, "left_hand"), (1, "right_hand"))}
    with torch.no_grad():
        con = []
        for h in (0, 1):
            v = body(res.rotmats[i], scene.betas[None], res.transl[i], vertices=ids[h]).vertices
            local = torch.einsum("tji,tkj->tki", scene.obj_rot, v - scene.obj_transl[:, None])
            con.append(scene.sdf.query(local).min(1).values < 0.01)
        con = torch.stack(con, 1).numpy()
    near = np.clip(np.round(times * FPS).astype(int), 0, len(t15) - 1)
    P = np.tile(np.eye(4), (len(times), 1, 1))
    P[:, :3, :3], P[:, :3, 3] = R, t
    name = Path(body.data_path).name if getattr(body, "data_path", None) else "body"
    return GraspMotion(fps=float(fps), frames=np.asarray(frames), trans=trm, poses=poses, betas=betas, gender=gender,
                       contact=con[near], object_poses=P, body_model=name, seed=0, warnings=notes)


def motion_geometry(body: BodyModel, poses: np.ndarray, trans: np.ndarray, betas: np.ndarray, geom: ObjectGeometry,
                    obj_rot: np.ndarray, obj_transl: np.ndarray, grid: SDFGrid | None = None, fps: float = 15.0,
                    cancel: threading.Event | None = None, body_every: int | None = None):
    """poses (T, 55, 3) axis-angle, trans (T, 3) -> the metrics' MotionGeometry, skinned in
    chunks of 64 frames (``cancel`` checked before each). The full mesh; or, with
    ``body_every``, only the hands and every ``body_every``-th other vertex (the hands first,
    then those: memory a fraction of the full mesh's, for long motions), the lowest vertex per
    frame kept for the floor."""
    from .metrics import MotionGeometry
    from .rotations import axis_angle_to_matrix

    hands = (body.vertex_set("left_hand").numpy(), body.vertex_set("right_hand").numpy())
    keep = None
    if body_every is not None:
        rest = np.setdiff1d(np.arange(body.num_vertices), np.concatenate(hands))[::body_every]
        keep = torch.as_tensor(np.concatenate([*hands, rest]))
    T = len(poses)
    V = np.empty((T, body.num_vertices if keep is None else len(keep), 3), np.float32)  # filled in place: no
    J = np.empty((T, fmt.NUM_JOINTS, 3), np.float32)  # second copy of a long motion's vertices
    low = np.empty(T, np.float32)
    b = torch.as_tensor(betas, dtype=torch.float32)[None]
    with torch.no_grad():
        for s in range(0, T, 64):
            check_cancel(cancel)
            out = body(axis_angle_to_matrix(torch.as_tensor(poses[s:s + 64], dtype=torch.float32)), b,
                       torch.as_tensor(trans[s:s + 64], dtype=torch.float32), vertices="all")
            v = out.vertices.numpy()
            low[s:s + 64] = v[:, :, 2].min(1)
            V[s:s + 64] = v if keep is None else v[:, keep.numpy()]
            J[s:s + 64] = out.joints.numpy()
    if keep is not None:
        nl = len(hands[0])
        hands = (np.arange(nl), np.arange(nl, nl + len(hands[1])))
    from .body.hand_parts import hand_parts

    m = MotionGeometry(J, V, hands, geom, np.asarray(obj_rot), np.asarray(obj_transl),
                       fps=fps, hand_parts=hand_parts(body), poses=np.asarray(poses).reshape(len(poses), -1, 3),
                       floor_z=low)
    m.grid = grid
    return m


def motion_metrics(body: BodyModel, m: GraspMotion, geom: ObjectGeometry, sdf: SDFGrid | None = None,
                   every: int = 1, cancel: threading.Event | None = None) -> dict:
    """Plausibility and naturalness metrics of a motion (every ``every``-th frame), exact SDF near
    the object; ``cancel`` is checked between the stages."""
    from .metrics import plausibility_metrics
    from .naturalness import naturalness_metrics

    sl = slice(None, None, every)
    P = m.object_poses[sl]
    mg = motion_geometry(body, m.poses[sl].reshape(-1, 55, 3), m.trans[sl], m.betas, geom, P[:, :3, :3], P[:, :3, 3],
                         sdf, fps=m.fps / every, cancel=cancel, body_every=8)
    mg.cancel = None if cancel is None else (lambda: check_cancel(cancel))
    nh = sum(len(h) for h in mg.hand_ids)
    out = plausibility_metrics(mg, body_ids_no_hands=np.arange(nh, mg.vertices.shape[1]))
    check_cancel(cancel)
    out.update(naturalness_metrics(mg))
    return out
