"""Guided sampling: scheduler + network + guidance, candidates, long clips by inpainting.

Works at the model's rate (15 Hz) on an object trajectory already in the world frame (z-up,
floor 0) and a start placement; ``api.generate`` does the resampling, validation and output.

A clip of L frames is cut into windows of T = 30 frames; window k > 0 starts ``T - overlap``
frames after the previous one (the last is aligned to the clip's end) and is sampled in its own
canonical frame (its first frame's pelvis at x = y = 0, facing -y: how training windows were cut),
with the overlap frames imposed (inpainting: at every step the known frames of x_n are replaced by
their noised values and those of x0 by the known motion), so the motion continues without a seam.
Each candidate (a batch row, with its own seed) follows its own chain of windows.
"""
from __future__ import annotations

import dataclasses
import functools
import os
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from .body.model import BodyModel
from .checkpoint import LoadedModel
from .geometry import ObjectGeometry, SDFGrid, bps_encode
from .guidance import GuidanceConfig, GuidanceContext, check_cancel, guide
from .representation import (MOTION_DIM, TRANSL, WRISTS, CanonicalFrame, identity_condition, object_condition, pack_motion,
                             unpack_motion)
from .rotations import matrix_to_quaternion, quaternion_to_matrix, slerp
from .scheduler import DDPMScheduler

FPS = 15.0


@dataclass(frozen=True)
class SamplerConfig:
    """How to sample. ``steps`` respaced diffusion steps (1000 = every step); guidance runs once
    at the first step n <= ``guide_at`` and, with ``blend``, the guided x0 is mixed into every
    later step as x0 = w x0_model + (1 - w) x0_guided, w = (n + 1) / N (the authors' release);
    ``reguide_last`` runs the guidance again on the final x0 (our addition)."""
    name: str = "fast"
    steps: int = 50
    eta: float = 1.0
    guidance: bool = True
    guide_at: int = 50
    blend: bool = True
    reguide_last: bool = False
    bf16: bool | None = None  # a bfloat16 copy of the network (guidance stays float32); None: where it is faster
    cache_kv: bool = True  # cross-attention keys/values of the conditions computed once per window
    overlap: int = 10  # frames shared with the previous window in long clips
    blend_frames: int = 0  # of those, the last ones are sampled freely and cross-faded (0: all imposed)
    lock: bool = False  # after sampling, held hands move rigidly with the object (grasp_lock.py; our addition)
    lock_settle: float | None = 0.001  # a held hand hovering farther than this (m) is moved onto the surface (None: not)
    lock_support: int = 15  # frames (15 Hz) a hold may be extended where the object moves with no hand on it (0: not)
    lock_lean: bool = True  # where a held wrist is beyond the arm's reach, the torso leans towards it (grasp_lock.lean)
    lock_close: bool = True  # each held hand is closed on the object with opposition first (finger_closure.py)
    look: bool = True  # the neck and head turn toward the object while it is reached for and handled (posture.py)
    plant: bool = True  # a standing foot stays where it stands (posture.plant_feet)
    upright: bool = True  # with the lock: no backward lean of the trunk beyond 4 degrees (posture.upright)
    reach_in: bool = True  # a hand already at a resting object at the first frame starts from a stance and reaches (posture.reach_in)
    guide: GuidanceConfig = GuidanceConfig()

    def replace(self, **kw) -> "SamplerConfig":
        g = {k[6:]: kw.pop(k) for k in list(kw) if k.startswith("guide_") and k != "guide_at"}
        cfg = dataclasses.replace(self, **kw)
        return dataclasses.replace(cfg, guide=dataclasses.replace(cfg.guide, **g)) if g else cfg


# The authors' public release: 1000 DDPM steps, guidance once at n = 50 (Adam, lr 1e-4; grasp
# stabilisation 100 iterations, feet 50, each contact hand 100), then the (n+1)/N blend.
PAPER = SamplerConfig(name="paper", steps=1000, eta=1.0, guide_at=50, blend=True, bf16=False,
                      guide=GuidanceConfig(gs_iters=100, gs_lr=1e-4, ho_iters=100, ho_lr=1e-4, feet_iters=50,
                                           feet_lr=1e-4, combined=False))
# Chosen by measurement (docs/EVALUATION.md): 50 respaced steps, a bf16 network (where the CPU or
# GPU runs bf16 faster than float32: see bf16_is_faster) with cached
# cross-attention keys/values, one combined guidance loop (each term on its own parameters) at a
# larger rate on vertex subsets, the grasp (wrist and hand shape) held at its segment-mean pose,
# G_HO free to move the contact arm, and long-clip windows whose last 5 overlap frames are
# sampled freely and cross-faded; then the grasp lock (held hands follow the object rigidly).
FAST = SamplerConfig(name="fast", steps=50, eta=1.0, guide_at=50, blend=True, bf16=None, reguide_last=False,
                     blend_frames=5, lock=True,
                     guide=GuidanceConfig(gs_iters=15, gs_lr=3e-3, ho_iters=15, ho_lr=3e-3, feet_iters=15, feet_lr=3e-3,
                                          lambda_ho=1.0, smooth_weight=30.0, combined=True, gs_anchor="mean",
                                          ho_arm=True, gs_fingers=10.0))
SAMPLERS = {"fast": FAST, "paper": PAPER}


@dataclass
class Scene:
    """One request at 15 Hz in the world: object geometry and poses, body, placement."""
    geom: ObjectGeometry
    sdf: SDFGrid
    obj_rot: torch.Tensor  # (L, 3, 3)
    obj_transl: torch.Tensor  # (L, 3)
    body: BodyModel
    betas: torch.Tensor  # (10,)
    ident_gender: str  # the gender given to the network
    start: CanonicalFrame  # the first window's canonical frame (from the placement)
    hand_ids: dict  # {0: ids, 1: ids} G_HO's vertex subsets of this body
    frames: int = field(init=False)

    def __post_init__(self):
        self.frames = int(self.obj_rot.shape[0])


@dataclass
class SampleResult:
    transl: torch.Tensor  # (C, L, 3) world, smplx convention
    rotmats: torch.Tensor  # (C, L, 55, 3, 3) (joint 0 in the world)
    kappa: torch.Tensor  # (C, L, 2, 3)
    seeds: list
    timings: dict
    reports: list = field(default_factory=list)
    reached: list = field(default_factory=list)  # per candidate, the frame its hands arrive from a stance (posture.reach_pass)


def window_starts(L: int, T: int, overlap: int) -> list[int]:
    """Window start frames covering L frames with windows of T; consecutive windows share at
    least ``overlap`` frames (the last is aligned to the end)."""
    if L <= T:
        return [0]
    if not 0 < overlap < T:
        raise ValueError(f"overlap must be in 1..{T - 1}, got {overlap}")
    step = T - overlap
    starts = list(range(0, L - T + 1, step))
    if starts[-1] != L - T:
        starts.append(L - T)
    return starts


_BF16_FASTER: dict = {}


def bf16_is_faster() -> bool:
    """Whether the CPU running this multiplies bfloat16 matrices faster than float32, measured once per
    process on the network's shapes (~0.1 s): CPUs with AMX or AVX512-BF16 do (about 2x), others
    emulate bfloat16 and run it 2-3x slower than float32. $DIFFGRASP_BF16=0/1 overrides."""
    env = os.environ.get("DIFFGRASP_BF16")
    if env in ("0", "1"):
        return env == "1"
    if "v" not in _BF16_FASTER:
        a, w = torch.randn(4 * 90, 256), torch.randn(512, 256)
        times = {}
        for dt in (torch.float32, torch.bfloat16):
            x, y = a.to(dt), w.to(dt)
            torch.nn.functional.linear(x, y)
            t = time.perf_counter()
            for _ in range(20):
                torch.nn.functional.linear(x, y)
            times[dt] = time.perf_counter() - t
        _BF16_FASTER["v"] = times[torch.bfloat16] < 0.8 * times[torch.float32]
    return _BF16_FASTER["v"]


def use_bf16(cfg: SamplerConfig) -> bool:
    return bf16_is_faster() if cfg.bf16 is None else bool(cfg.bf16)


def sampling_net(net: torch.nn.Module, cfg: SamplerConfig) -> tuple[torch.nn.Module, torch.dtype]:
    """The network to sample with: a bfloat16 copy where that is faster (``use_bf16``), else itself."""
    if use_bf16(cfg):
        import copy

        return copy.deepcopy(net).to(torch.bfloat16).eval(), torch.bfloat16
    return net.eval(), torch.float32


def _shift_transl(x: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """The motion (..., MOTION_DIM) with d (3,) added to its root translation."""
    if not bool(d.abs().max() > 0):
        return x
    x = x.clone()
    x[..., TRANSL] = x[..., TRANSL] + d.to(x.dtype)
    return x


def training_rest_pelvis(config: dict):
    """The rest pelvis of the body a model was trained with, as (at_zero (3,), dirs (3, 10)) so that
    pelvis(betas) = at_zero + dirs @ betas; the network's root translation is relative to it (smplx's
    ``transl`` convention). From the model's config (recorded by training), else, for older
    models trained without ``--body``, the bundled free body's. None where unknown."""
    rp = config.get("rest_pelvis")
    if rp is not None:
        return torch.tensor(rp["at_zero"], dtype=torch.float64), torch.tensor(rp["dirs"], dtype=torch.float64)
    if (config.get("train") or {}).get("body") is None:
        return _free_body_rest_pelvis()
    return None


@functools.lru_cache(maxsize=1)
def _free_body_rest_pelvis():
    """The free body's, read once per process (not on every request of an older model)."""
    from .body.model import BUNDLED_BODY_DIR, load_body_model

    return rest_pelvis_params(load_body_model(BUNDLED_BODY_DIR))


def rest_pelvis_params(body: BodyModel):
    """(at_zero (3,), dirs (3, NB)) of a body's rest pelvis, linear in the betas."""
    nb = body.num_betas
    with torch.no_grad():
        j = body.rest_joints(torch.cat([torch.zeros(1, nb), torch.eye(nb)]).to(body.J_template.dtype))[:, 0]
    return j[0].double(), (j[1:] - j[:1]).T.double()


class Sampler:
    """Binds a loaded model to a sampler configuration (bf16 copy and scheduler made once)."""

    def __init__(self, model: LoadedModel, cfg: SamplerConfig = FAST):
        self.model, self.cfg = model, cfg
        self.net, self.dtype = sampling_net(model.net, cfg)
        self.T = model.net.cfg.frames
        self.stages = 1  # diffusion chains per window (the progress bar's units)
        self.sched = DDPMScheduler(model.net.cfg.max_steps)
        self.sched.set_timesteps(min(cfg.steps, self.sched.N))
        self.stats = model.stats
        self.basis = model.basis.cpu().numpy()
        self._train_pelvis = training_rest_pelvis(model.config)

    def pelvis_shift(self, body: BodyModel, betas: torch.Tensor) -> torch.Tensor:
        """(3,) the training body's rest pelvis minus this body's, for these betas: the network's
        root translation + this = the body's own (zero when they are the same body). Without it, a
        body whose origin is not at its pelvis (real SMPL-X files: tens of cm from it) would stand
        that far off where the model put it."""
        if self._train_pelvis is None:
            return torch.zeros(3)
        at0, dirs = self._train_pelvis
        b = betas.double()[: dirs.shape[1]]
        with torch.no_grad():
            return (at0 + dirs[:, : len(b)] @ b - body.rest_joints(betas)[0].double()).float()

    # --- conditions of one window for C candidates in their canonical frames ---
    def conditions(self, scene: Scene, sl: slice, frames: list[CanonicalFrame]):
        W, bps = [], []
        c = torch.as_tensor(scene.geom.centroid, dtype=torch.float32)
        for cf in frames:
            R = cf.rotations(scene.obj_rot[sl])
            t = cf.points(scene.obj_transl[sl])
            W.append(object_condition(R, t, c))
            bps.append(torch.as_tensor(bps_encode(scene.geom, self.basis, R.numpy(), t.numpy(), workers=1)))
        W, bps = torch.stack(W).float(), torch.stack(bps).float()
        ident = identity_condition(scene.betas.numpy(), scene.ident_gender)[None].expand(len(frames), -1)
        return W, bps, ident

    def sample(self, scene: Scene, seeds: list[int], progress=None, cancel: threading.Event | None = None) -> SampleResult:
        """Sample len(seeds) candidates for the whole scene. ``progress(fraction, stage)``."""
        cfg, T, L = self.cfg, self.T, scene.frames
        C = len(seeds)
        pad = max(0, T - L)  # short requests: hold the last pose to fill one window
        if pad:
            scene = dataclasses.replace(scene, obj_rot=torch.cat([scene.obj_rot, scene.obj_rot[-1:].expand(pad, 3, 3)]),
                                        obj_transl=torch.cat([scene.obj_transl, scene.obj_transl[-1:].expand(pad, 3)]))
        Lp = scene.frames
        starts = window_starts(Lp, T, cfg.overlap)
        gens = [torch.Generator().manual_seed(int(s)) for s in seeds]
        J0 = scene.body.rest_joints(scene.betas)[0]  # rest pelvis (global orientation turns about it)
        d = self.pelvis_shift(scene.body, scene.betas)  # network root translation -> this body's
        out_tr = torch.zeros(C, Lp, 3)
        out_rm = torch.eye(3).repeat(C, Lp, 55, 1, 1)
        out_kappa = torch.zeros(C, Lp, 2, 3)
        done_to = 0
        timings = {"conditions": 0.0, "denoise": 0.0, "guidance": 0.0}
        reports = []
        betas = scene.betas[None].expand(C, -1)
        per_window = len(self.sched.timesteps)
        total_units = len(starts) * (per_window * self.stages + (20 if cfg.guidance else 0))
        unit = [0]

        def tick(k=1, stage="denoising"):
            unit[0] += k
            if progress is not None:
                progress(min(unit[0] / total_units, 1.0), stage)

        for w, s in enumerate(starts):
            check_cancel(cancel)
            sl = slice(s, s + T)
            t0 = time.perf_counter()
            if w == 0:
                frames = [scene.start] * C
            else:
                with torch.no_grad():
                    pel = scene.body(out_rm[:, s], betas, out_tr[:, s]).joints[:, 0]
                frames = [CanonicalFrame.facing(out_rm[b, s, 0], pel[b]) for b in range(C)]
            W, bps, ident = self.conditions(scene, sl, frames)
            known = known_x = None
            n_known = max(0, done_to - s)
            if n_known > 0:
                known_x = torch.zeros(C, T, MOTION_DIM)
                for b, cf in enumerate(frames):
                    go, tr = cf.body(out_rm[b, s:done_to, 0], out_tr[b, s:done_to], J0)
                    rm = torch.cat([go[:, None], out_rm[b, s:done_to, 1:]], 1)
                    with torch.no_grad():
                        jts = scene.body(rm, scene.betas, tr).joints
                    kap = jts[:, list(WRISTS)] - W[b, :n_known, None, 0:3]
                    known_x[b, :n_known] = pack_motion(tr - d, rm, kap)
                known = torch.zeros(C, T, dtype=torch.bool)
                known[:, :max(1, n_known - cfg.blend_frames)] = True
            timings["conditions"] += time.perf_counter() - t0
            ctx = GuidanceContext(scene.body, betas, W, scene.sdf, scene.hand_ids,
                                  scene.body.vertex_set("soles"), known=known, cancel=cancel,
                                  pen_ids={h: scene.body.vertex_set(n)[::4] for h, n in
                                           ((0, "left_hand"), (1, "right_hand"))})
            x0, rep = self._window(ctx, W, bps, ident, gens, known, known_x, timings, tick, cancel, d)
            reports.append(rep)
            u = unpack_motion(x0)
            n_imp = int(known[0].sum()) if known is not None else 0
            for b, cf in enumerate(frames):
                inv = cf.inverse()
                go, tr = inv.body(u["rotmats"][b, :, 0], u["transl"][b] + d, J0)
                rm_w = torch.cat([go[:, None], u["rotmats"][b, :, 1:]], 1)
                R = inv.rotations(torch.eye(3))  # kappa is a world offset: rotate it back
                kap_w = u["kappa"][b] @ R.T
                if n_known > n_imp:  # cross-fade the freely sampled part of the overlap
                    j = torch.arange(n_imp, n_known)
                    w = ((j - n_imp + 1).float() / (n_known - n_imp + 1))
                    sl_o = slice(s + n_imp, s + n_known)
                    q0 = matrix_to_quaternion(out_rm[b, sl_o])
                    q1 = matrix_to_quaternion(rm_w[n_imp:n_known])
                    rm_w[n_imp:n_known] = quaternion_to_matrix(slerp(q0, q1, w[:, None, None]))
                    tr[n_imp:n_known] = out_tr[b, sl_o] * (1 - w[:, None]) + tr[n_imp:n_known] * w[:, None]
                    kap_w[n_imp:n_known] = out_kappa[b, sl_o] * (1 - w[:, None, None]) + kap_w[n_imp:n_known] * w[:, None, None]
                new = slice(s + n_imp, s + T)
                out_tr[b, new] = tr[n_imp:]
                out_rm[b, new] = rm_w[n_imp:]
                out_kappa[b, new] = kap_w[n_imp:]
            done_to = s + T
        keep = slice(0, L)
        return SampleResult(out_tr[:, keep], out_rm[:, keep], out_kappa[:, keep], list(seeds), timings, reports)

    def _diffuse(self, net, memory, D: int, gens, known_n, known, cancel, tick, hook=None) -> torch.Tensor:
        """One reverse diffusion of a window for C candidates: normalised x (C, T, D). ``known``
        (C, T) frames are imposed (inpainting on x_n and x0); ``hook(n, x0) -> x0`` may change
        the model's x0 before each scheduler step (guidance)."""
        cfg, sched, dt = self.cfg, self.sched, self.dtype
        C, T = memory.shape[0], self.T
        kv = net.memory_kv(memory) if cfg.cache_kv else None
        x = torch.stack([torch.randn(T, D, generator=g) for g in gens])
        km = known[..., None] if known is not None else None
        for n in sched.timesteps.tolist():
            check_cancel(cancel)
            nn_ = torch.full((C,), n, dtype=torch.long)
            if km is not None:  # inpainting: the known frames at this noise level
                noise = torch.stack([torch.randn(T, D, generator=g) for g in gens])
                x = torch.where(km, sched.add_noise(known_n, noise, nn_), x)
            with torch.no_grad():
                x0 = (net.denoise_cached(x.to(dt), nn_, kv) if kv is not None else net.denoise(x.to(dt), nn_, memory)).float()
            if km is not None:
                x0 = torch.where(km, known_n, x0)
            if hook is not None:
                x0 = hook(n, x0)
            prev = sched.previous_timestep(n)
            if prev < 0:
                x = x0
            else:
                noise = torch.stack([torch.randn(T, D, generator=g) for g in gens])
                x = sched.step(x0, n, x, eta=cfg.eta, noise=noise)
            tick()
        return x

    def _window(self, ctx, W, bps, ident, gens, known, known_x, timings, tick, cancel, shift=None):
        """One window; x0 in the network's space; guidance sees it in the body's (+ shift)."""
        cfg, st = self.cfg, self.stats
        shift = torch.zeros(3) if shift is None else shift
        dt = self.dtype
        t0 = time.perf_counter()
        with torch.no_grad():
            memory = self.net.encode(st.norm_obj(W).to(dt), st.norm_bps(bps).to(dt), ident.to(dt))
        known_n = st.norm_motion(known_x) if known_x is not None else None
        state = {"guided": None, "report": {}, "t": t0}
        N = self.sched.N

        def hook(n, x0):
            if cfg.guidance and state["guided"] is None and n <= cfg.guide_at:
                timings["denoise"] += time.perf_counter() - state["t"]
                t1 = time.perf_counter()
                g, state["report"] = guide(_shift_transl(st.denorm_motion(x0), shift), ctx, cfg.guide)
                state["guided"] = st.norm_motion(_shift_transl(g, -shift))
                timings["guidance"] += time.perf_counter() - t1
                tick(20, "guidance")
                state["t"] = time.perf_counter()
            if state["guided"] is not None:
                w = (n + 1) / N if cfg.blend else 0.0
                x0 = w * x0 + (1 - w) * state["guided"]
            return x0

        x = self._diffuse(self.net, memory, st.motion_mean.shape[0], gens, known_n, known, cancel, tick, hook)
        timings["denoise"] += time.perf_counter() - state["t"]
        report = state["report"]
        out = st.denorm_motion(x)
        if cfg.guidance and cfg.reguide_last:
            t1 = time.perf_counter()
            out, report2 = guide(_shift_transl(out, shift), ctx, cfg.guide)
            out = _shift_transl(out, -shift)
            report["last"] = report2
            timings["guidance"] += time.perf_counter() - t1
        if known is not None:
            out = torch.where(known[..., None], known_x, out)
        return out, report


class BaselineSampler(Sampler):
    """An OMOMO baseline (baselines.METHODS) through the same windows, inpainting and scheduler:
    its stages run one after the other in each window, each on its own network and statistics;
    no guidance (as the paper ran them)."""

    def __init__(self, models: dict, cfg: SamplerConfig = FAST):
        first = next(iter(models.values()))
        super().__init__(first, dataclasses.replace(cfg, guidance=False))
        self.models = models
        self.stages = len(models)
        self.nets = {name: self.net if m is first else sampling_net(m.net, cfg)[0] for name, m in models.items()}

    def _window(self, ctx, W, bps, ident, gens, known, known_x, timings, tick, cancel, shift=None):
        from .baselines import TASKS, assemble, norm_hands, target_of_motion

        dt = self.dtype
        t0 = time.perf_counter()
        outs = {}
        hands = None
        for name, m in self.models.items():
            st, task = m.stats, TASKS[name]
            h_n = norm_hands(hands, st).to(dt) if "hands" in task.conditions else None
            with torch.no_grad():
                memory = self.nets[name].encode(st.norm_obj(W).to(dt), st.norm_bps(bps).to(dt), None, h_n)
            known_n = st.norm_motion(target_of_motion(name, known_x, W)) if known_x is not None else None
            x = self._diffuse(self.nets[name], memory, task.dim, gens, known_n, known, cancel, tick)
            outs[name] = st.denorm_motion(x)
            if name == "hands":
                hands = outs[name]
        out = assemble({k: v for k, v in outs.items() if k != "hands"}, W, ctx.body, ctx.betas)
        if known is not None:
            out = torch.where(known[..., None], known_x, out)
        timings["denoise"] += time.perf_counter() - t0
        return out, {"stages": list(self.models)}


# --- ranking candidates ---
def _held_frames(scene: Scene, sds: list, locals_: list, obj_rot: np.ndarray, parts, normals) -> np.ndarray:
    """The hold measure's held frames (metrics.hold_frames, the metric's exact normals) of a part
    of one candidate at 15 Hz: hand vertices' grid distances [(T, n_h)], object-frame positions
    [(T, n_h, 3)] and the object's rotations (T, 3, 3)."""
    from .metrics import exact_near, hold_frames

    sd = [exact_near(d, p, scene.geom) for d, p in zip(sds, locals_)]  # contact in millimetres
    return hold_frames(sd, locals_, parts, obj_rot, normals)["held"]


SCORE_CHUNK = 512  # frames skinned and measured at once by quick_scores


def quick_scores(scene: Scene, res: SampleResult, cancel=None) -> list[dict]:
    """Cheap plausibility per candidate at 15 Hz from the SDF grid (hand vertices, soles):
    penetration p95 (mm), support ratio, held ratio (the hold measure), in-grasp sliding (mm/s),
    floor depth (mm), the share of
    the frames to hold in which each hand holds (held_left, held_right; None without such
    frames) and a score (lower is better) used to rank candidates. Measured in parts of
    SCORE_CHUNK frames, keeping per-frame summaries only: memory bounded for long clips."""
    from .body.hand_parts import hand_parts
    from .metrics import exact_normals, moving_frames, need_hand_frames

    body, C = scene.body, res.transl.shape[0]
    ids = torch.cat([body.vertex_set("left_hand"), body.vertex_set("right_hand"), body.vertex_set("soles")])
    nl, nr = len(body.vertex_set("left_hand")), len(body.vertex_set("right_hand"))
    Rt, tt = scene.obj_rot, scene.obj_transl
    L = res.transl.shape[1]
    R64, t64 = Rt.double().numpy(), tt.double().numpy()
    # support: frames where the object moves or is above its lowest, as the plausibility metrics count them
    need = torch.as_tensor(moving_frames(R64, t64) | (t64[:, 2] > t64[:, 2].min() + 0.01))
    need_hold = need_hand_frames(R64, t64)
    parts, normals = hand_parts(body), exact_normals(scene.geom)
    spans = ((0, nl), (nl, nl + nr))
    out = []
    for b in range(C):
        nearest = torch.empty(L, 2)  # per frame and hand: the nearest hand vertex's distance
        low = torch.empty(L)  # per frame: the lowest sole vertex
        held = np.zeros(L, bool)  # per frame: the hold measure's verdict
        slide_sum, slide_n, prev = 0.0, 0, None  # sliding over consecutive touching frames (across parts too)
        with torch.no_grad():
            for s in range(0, L, SCORE_CHUNK):
                check_cancel(cancel)
                e = min(L, s + SCORE_CHUNK)
                v = body(res.rotmats[b, s:e], scene.betas[None], res.transl[b, s:e], vertices=ids).vertices
                lc = torch.einsum("tji,tkj->tki", Rt[s:e], v - tt[s:e, None])
                d = scene.sdf.query(lc)  # (frames, n)
                hands = [d[:, lo:hi] for lo, hi in spans]
                locs = [lc[:, lo:hi] for lo, hi in spans]
                for h in range(2):
                    nearest[s:e, h] = hands[h].min(1).values
                    loc, touch = locs[h], hands[h] < 0.005
                    if prev is not None:  # the pair across the part boundary
                        loc, touch = torch.cat([prev[0][h], loc]), torch.cat([prev[1][h], touch])
                    both = touch[1:] & touch[:-1]
                    if both.any():
                        step = (loc[1:] - loc[:-1]).norm(dim=-1)[both]
                        slide_sum, slide_n = slide_sum + float(step.double().sum()), slide_n + int(step.numel())
                prev = ([x[-1:] for x in locs], [x[-1:] < 0.005 for x in hands])
                low[s:e] = v[:, nl + nr:, 2].min(1).values
                if need_hold[s:e].any():
                    held[s:e] = _held_frames(scene, [x.numpy() for x in hands], [x.numpy() for x in locs],
                                             R64[s:e], parts, normals)
        deepest = (-nearest).clamp_min(0) * 1000
        near = nearest < 0.02
        pen = deepest[near] if near.any() else torch.zeros(1)
        held_h = nearest < 0.015  # (L, 2)
        support = float(held_h.any(1)[need].float().mean()) if need.any() else 1.0
        share = held_h[need].float().mean(0).tolist() if need.any() else [None, None]  # nothing to hold
        sliding = slide_sum / slide_n * 1000 * FPS if slide_n else 0.0
        floor = float((-low).clamp_min(0).mean() * 1000)
        p95 = float(torch.quantile(pen.float(), 0.95))
        hold = float(held[need_hold].mean()) if need_hold.any() else 1.0
        score = p95 + 50.0 * (1 - support) + 50.0 * (1 - hold) + 0.05 * sliding + floor
        out.append({"penetration_p95_mm": p95, "support_ratio": support, "hold_ratio": hold, "sliding_mm_s": sliding,
                    "floor_mm": floor, "held_left": share[0], "held_right": share[1], "score": score})
    return out


