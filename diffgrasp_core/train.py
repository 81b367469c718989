"""Training: ``python -m diffgrasp_core train --data DIR --config small --out DIR``.

Single process on CPU or GPU, or several through ``torchrun`` (DistributedDataParallel; gloo on
CPU, nccl on GPU). Resumable: ``OUT/checkpoint/`` holds weights, optimiser state and the step
(safetensors + JSON) and the weights' moving average (``ema``, what is validated and released);
rerunning the same command continues from it. ``OUT`` itself always holds
the latest released-format model (config.json, model.safetensors, stats.safetensors) and
``train_log.jsonl`` (one line of losses per log interval).
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .checkpoint import save_model
from .losses import LossConfig, diffgrasp_losses
from .network import DiffGraspNet, NetworkConfig
from .representation import NormStats
from .scheduler import DDPMScheduler


class TrainError(ValueError):
    """A training run cannot start as asked; the message says why and what to do."""


@dataclass(frozen=True)
class TrainConfig:
    data: str
    out: str
    preset: str = "small"
    steps: int = 30000
    batch: int = 32
    lr: float = 1e-4
    seed: int = 0
    workers: int = 2
    log_every: int = 50
    ckpt_every: int = 500
    val_every: int = 1000
    val_windows: int = 64
    stats_windows: int = 2000
    window: int = 30
    stride: int = 15
    contact_threshold: float = 0.01
    grad_clip: float = 1.0
    ema: float = 0.999  # decay of the weights' exponential moving average (what is validated and released); 0: off
    bps_cache: bool = True  # per-window BPS cached on local disk (.cache/diffgrasp/bps)
    bf16: bool | None = None  # autocast the network in bfloat16 (fp32 losses); None: on GPUs and on CPUs where it is faster
    body: str | None = None  # SMPL-X folder; None = the bundled free body
    init: str | None = None  # a released model folder to start from (its weights, stats and step count)
    task: str = "diffgrasp"  # or a baseline stage (baselines.TASKS: hands, body, body_fingers, fingers): L_diff only
    loss: LossConfig = LossConfig()
    net_overrides: dict | None = None

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return d


def _dist():
    ws = int(os.environ.get("WORLD_SIZE", "1"))
    if ws > 1 and not torch.distributed.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        torch.distributed.init_process_group(backend)
    rank = torch.distributed.get_rank() if ws > 1 else 0
    return ws, rank


def _to(batch: dict, device) -> dict:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def compute_stats(ds, n: int, seed: int, target=None) -> NormStats:
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(ds), size=min(n, len(ds)), replace=False)
    motions, objs, bps = [], [], []
    for i in idx:
        it = ds[int(i)]
        motions.append(it["motion"] if target is None else target(it))
        objs.append(it["obj"])
        bps.append(it["bps"].reshape(-1, 3)[:: 37])
    return NormStats.compute(torch.cat(motions), torch.cat(objs), torch.cat(bps))


INIT_STATS_WINDOWS = 500  # windows measured to widen an --init model's normalisation
WIDEN = 2.0  # a feature is widened when the data's spread about the model's mean exceeds this many model std


def widen_stats(model: NormStats, data: NormStats) -> tuple[NormStats, int]:
    """The model's normalisation with each motion and object feature's std raised to the data's
    spread about the model's mean (sqrt(std^2 + shift^2)) where that is more than WIDEN times
    the model's std; means unchanged (the network's other features keep their meaning). Returns
    the stats and the number of features widened."""
    def one(m_mean, m_std, d_mean, d_std):
        spread = torch.sqrt(d_std ** 2 + (d_mean - m_mean) ** 2)
        wide = spread > WIDEN * m_std
        return torch.where(wide, spread, m_std), int(wide.sum())

    ms, nm = one(model.motion_mean, model.motion_std, data.motion_mean, data.motion_std)
    os_, no = one(model.obj_mean, model.obj_std, data.obj_mean, data.obj_std)
    return dataclasses.replace(model, motion_std=ms, obj_std=os_), nm + no


def _save_ckpt(folder: Path, net, opt, step: int, extra: dict, ema_net=None) -> None:
    from safetensors.torch import save_file

    tmp = folder.with_name(folder.name + ".tmp")
    tmp.mkdir(parents=True, exist_ok=True)
    net = getattr(net, "module", net)
    for name, m in (("model", net), ("ema", ema_net)):
        if m is not None:
            save_file({k: v.detach().contiguous().cpu() for k, v in m.state_dict().items()}, str(tmp / f"{name}.safetensors"))
    names = {id(p): n for n, p in net.named_parameters()}
    ost = {}
    for group in opt.param_groups:
        for p in group["params"]:
            s = opt.state.get(p, {})
            for k, v in s.items():
                ost[f"{names[id(p)]}::{k}"] = torch.as_tensor(v).detach().contiguous().cpu()
    save_file(ost, str(tmp / "optim.safetensors"))
    (tmp / "state.json").write_text(json.dumps({"step": step, **extra}))
    if folder.exists():
        import shutil

        shutil.rmtree(folder)
    tmp.rename(folder)


def _load_ckpt(folder: Path, net, opt) -> int:
    from safetensors.torch import load_file

    net.load_state_dict(load_file(str(folder / "model.safetensors")))
    ost = load_file(str(folder / "optim.safetensors"))
    params = dict(net.named_parameters())
    for key, v in ost.items():
        name, k = key.split("::")
        opt.state[params[name]][k] = v.to(params[name].device) if k != "step" else v
    return int(json.loads((folder / "state.json").read_text())["step"])


def _contact_stats(ds, out: Path, say) -> dict:
    """The data's contact statistics guidance uses (see data.dataset.contact_statistics),
    measured once per run and kept in OUT/contact_stats.safetensors."""
    from safetensors.torch import load_file, save_file

    from .data.dataset import contact_statistics

    f = out / "contact_stats.safetensors"
    meta = out / "contact_stats.json"
    if f.exists() and meta.exists():
        return {**json.loads(meta.read_text()), **load_file(str(f))}
    t = time.time()
    st = contact_statistics(ds)
    save_file({"hand_contact_rest": st["hand_contact_rest"].contiguous()}, str(f))
    meta.write_text(json.dumps({k: v for k, v in st.items() if k != "hand_contact_rest"}))
    say(f"contact statistics ({time.time() - t:.1f} s): wrist contact threshold {st['wrist_threshold'] * 100:.1f} cm "
        f"(F1 {st['wrist_f1']:.3f}), {st['hand_contact_rest'].shape[1]} contact vertices per hand")
    return st


def _load_init(cfg: TrainConfig, ds, net_cfg):
    """A released model to continue training from: same network settings and BPS basis required."""
    from .checkpoint import load_model

    init = load_model(cfg.init)
    if init.net.cfg != net_cfg:
        raise TrainError(f"--init {cfg.init} holds a network with other settings than preset "
                         f"'{cfg.preset}' ({init.net.cfg} vs {net_cfg}); pass the preset it was trained with")
    if tuple(init.basis.shape) != tuple(ds.basis.shape) or not np.allclose(init.basis.numpy(), ds.basis, atol=1e-6):
        raise TrainError(f"--init {cfg.init} was trained with another BPS basis than this dataset's")
    return init


def train(cfg: TrainConfig, progress=print) -> Path:
    from .body.model import load_body_model
    from .data.dataset import WindowDataset

    ws, rank = _dist()
    device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if torch.cuda.is_available() else "cpu")
    torch.manual_seed(cfg.seed + rank)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    say = progress if rank == 0 else (lambda *a, **k: None)
    cfg_path = out / "train_config.json"
    if rank > 0:  # rank 0 checks and writes the run's settings; the others wait for it
        torch.distributed.barrier()
    elif cfg_path.exists():
        old = json.loads(cfg_path.read_text())
        keep = ("steps", "log_every", "ckpt_every", "val_every", "workers", "ema")
        a = {k: v for k, v in old.items() if k not in keep}
        b = {k: v for k, v in json.loads(json.dumps(cfg.to_dict())).items() if k not in keep}
        if a != b:
            raise TrainError(f"{out} holds a run with other settings ({cfg_path}); use another --out")
    else:
        cfg_path.write_text(json.dumps(cfg.to_dict(), indent=1))
    if rank == 0 and ws > 1:
        torch.distributed.barrier()

    from .sampling import rest_pelvis_params

    body = load_body_model(cfg.body)  # on the CPU for the rest pelvis (recorded in the config), then moved
    rest_pelvis = {k: v.tolist() for k, v in zip(("at_zero", "dirs"), rest_pelvis_params(body))}
    body = body.to(device)
    task = None
    over = dict(cfg.net_overrides or {})
    if cfg.task != "diffgrasp":
        from .baselines import TASKS

        if cfg.task not in TASKS:
            raise TrainError(f"unknown task {cfg.task!r}: use diffgrasp or one of {', '.join(TASKS)}")
        task = TASKS[cfg.task]
        over.update(motion_dim=task.dim, conditions=task.conditions)
    net_cfg = NetworkConfig.preset(cfg.preset, frames=cfg.window, **over)
    ds = WindowDataset(cfg.data, "train", window=cfg.window, stride=cfg.stride, body=load_body_model(cfg.body),
                       contact_threshold=cfg.contact_threshold, bps_cache=cfg.bps_cache)
    val = None
    if "val" in ds.index.split:
        val = WindowDataset(cfg.data, "val", window=cfg.window, stride=cfg.stride, body=ds.body, basis=ds.basis,
                            contact_threshold=cfg.contact_threshold)
    say(f"data: {len(ds)} training windows from {len(ds.clips)} clips, {len(ds.object_ids)} objects, "
        f"{len(ds.subjects)} subjects" + (f"; {len(val)} validation windows" if val else ""))
    init = _load_init(cfg, ds, net_cfg) if cfg.init else None
    stats_file = out / "stats.safetensors"
    if init is not None:
        # the model's normalisation, widened where the new data varies far more than the model's
        # did (a joint the old data held still would otherwise read as errors of tens of std)
        t = time.time()
        data_stats = compute_stats(ds, min(cfg.stats_windows, INIT_STATS_WINDOWS), cfg.seed,
                                   None if task is None else task.target)
        stats, widened = widen_stats(init.stats.to("cpu"), data_stats)
        say(f"normalisation stats of --init, {widened} features widened to this data's spread "
            f"({min(cfg.stats_windows, INIT_STATS_WINDOWS)} windows, {time.time() - t:.1f} s)")
    elif stats_file.exists():
        stats = NormStats.load(stats_file)
    else:
        t = time.time()
        stats = compute_stats(ds, cfg.stats_windows, cfg.seed, None if task is None else task.target)
        say(f"normalisation stats from {min(cfg.stats_windows, len(ds))} windows ({time.time() - t:.1f} s)")
    stats = stats.to(device)
    contact = _contact_stats(ds, out, say) if rank == 0 and task is None else None
    sdf_vals, sdf_lo, sdf_hi = (t.to(device) for t in ds.sdf_bank())
    val_sdf = tuple(t.to(device) for t in val.sdf_bank()) if val else None

    net = DiffGraspNet(net_cfg).to(device)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    step = 0
    ck = out / "checkpoint"
    if ck.exists():
        step = _load_ckpt(ck, net, opt)
        say(f"resumed from {ck} at step {step}")
    elif init is not None:
        net.load_state_dict({k: v.float() for k, v in init.net.state_dict().items()})
        step = int(init.config.get("steps", 0))
        say(f"started from the model in {cfg.init} (trained {step} steps; fresh optimiser state)")
    ema_net, ema_updates = None, 0
    if cfg.ema > 0:  # the weights' moving average: a copy of the network, never trained directly
        import copy

        ema_net = copy.deepcopy(net).eval()
        for p_ in ema_net.parameters():
            p_.requires_grad_(False)
        if (ck / "ema.safetensors").exists():
            from safetensors.torch import load_file

            ema_net.load_state_dict(load_file(str(ck / "ema.safetensors")))
            ema_updates = int(json.loads((ck / "state.json").read_text()).get("ema_updates", 0))
        say(f"weights' moving average: decay {cfg.ema}" + (f" (resumed, {ema_updates} updates)" if ema_updates
                                                           else " (from the current weights)"))
    released = ema_net if ema_net is not None else net  # what is validated and saved as the model
    model = torch.nn.parallel.DistributedDataParallel(net) if ws > 1 else net
    say(f"network '{cfg.preset}': {net.num_parameters() / 1e6:.2f} M parameters, device {device}, world size {ws}")
    sched = DDPMScheduler(net_cfg.max_steps)

    gen = torch.Generator().manual_seed(cfg.seed * 1000 + rank + step)
    sampler = torch.utils.data.RandomSampler(ds, replacement=True, num_samples=10**9, generator=gen)
    loader = torch.utils.data.DataLoader(ds, batch_size=cfg.batch, sampler=sampler, num_workers=cfg.workers,
                                         persistent_workers=cfg.workers > 0, drop_last=True,
                                         worker_init_fn=lambda _: torch.set_num_threads(1))
    log = open(out / "train_log.jsonl", "a") if rank == 0 else None
    if cfg.bf16 is None:
        from .sampling import bf16_is_faster

        autocast = device.type == "cuda" or bf16_is_faster()
    else:
        autocast = cfg.bf16
    say(f"bfloat16 autocast: {'on' if autocast else 'off'}")

    def loss_on(batch, sdf_bank, g=None, module=None):
        x0 = stats.norm_motion(batch["motion"] if task is None else task.target(batch))
        B = x0.shape[0]
        n = torch.randint(0, sched.N, (B,), generator=g, device="cpu").to(device)
        noise = torch.randn(x0.shape, generator=g, device="cpu").to(device)
        x_n = sched.add_noise(x0, noise, n)
        ident, hands = batch["ident"], None
        if task is not None:  # a baseline stage: no identity input, maybe the true wrists
            from .baselines import TASKS, norm_hands

            ident = None
            if "hands" in task.conditions:
                hands = norm_hands(TASKS["hands"].target(batch), stats)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=autocast):
            x0_hat = (module or model)(x_n, n, stats.norm_obj(batch["obj"]), stats.norm_bps(batch["bps"]), ident, hands)
        if task is not None:
            diff = ((x0_hat.float() - x0) ** 2).mean()
            return {"diff": diff, "total": diff}
        oi = batch["object_index"]
        sdf = (sdf_bank[0][oi], sdf_bank[1][oi], sdf_bank[2][oi])
        return diffgrasp_losses(x0_hat.float(), x0, batch, stats, body, sdf, cfg.loss)

    def validate():  # the weights that are released: the moving average where there is one
        net.eval()
        g = torch.Generator().manual_seed(1234)
        tot, cnt = {}, 0
        with torch.no_grad():
            for s in range(0, min(cfg.val_windows, len(val)), cfg.batch):
                items = [val[i] for i in range(s, min(s + cfg.batch, cfg.val_windows, len(val)))]
                batch = _to({k: torch.stack([it[k] for it in items]) for k in items[0]}, device)
                ls = loss_on(batch, val_sdf, g, module=released)  # unwrapped: rank 0 alone, no collectives
                for k, v in ls.items():
                    tot[k] = tot.get(k, 0.0) + float(v) * len(items)
                cnt += len(items)
        net.train()
        return {k: v / cnt for k, v in tot.items()}

    net.train()
    t0, t_last, s_last = time.time(), time.time(), step
    acc = {}
    it = iter(loader)
    while step < cfg.steps:
        batch = _to(next(it), device)
        losses = loss_on(batch, (sdf_vals, sdf_lo, sdf_hi))
        opt.zero_grad(set_to_none=True)
        losses["total"].backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
        opt.step()
        step += 1
        if ema_net is not None:  # (warm-up: early in training the average follows the weights more closely)
            d = min(cfg.ema, step / (step + 9))
            with torch.no_grad():
                ep, npar = list(ema_net.parameters()), list(net.parameters())
                torch._foreach_lerp_(ep, npar, 1 - d)
                for eb, nb in zip(ema_net.buffers(), net.buffers()):
                    eb.copy_(nb)
            ema_updates += 1
        for k, v in losses.items():
            acc[k] = acc.get(k, 0.0) + float(v.detach())
        if rank == 0 and (step % cfg.log_every == 0 or step == cfg.steps):
            nlog = step - s_last
            rate = nlog / max(time.time() - t_last, 1e-9)
            rec = {"step": step, **{k: v / nlog for k, v in acc.items()}, "steps_per_s": rate, "time": time.time() - t0}
            eta = (cfg.steps - step) / max(rate, 1e-9)
            say(f"step {step}/{cfg.steps} " + " ".join(f"{k} {v / nlog:.4f}" for k, v in acc.items())
                + f" | {rate:.2f} it/s, ETA {eta / 60:.1f} min")
            if val is not None and (step % cfg.val_every == 0 or step == cfg.steps):
                rec["val"] = validate()
                say("  validation " + " ".join(f"{k} {v:.4f}" for k, v in rec["val"].items()))
            log.write(json.dumps(rec) + "\n")
            log.flush()
            acc, t_last, s_last = {}, time.time(), step
        if rank == 0 and (step % cfg.ckpt_every == 0 or step == cfg.steps):
            _save_ckpt(ck, net, opt, step, {"preset": cfg.preset, "ema_updates": ema_updates}, ema_net)
            if task is None:
                save_model(out, released, stats, torch.as_tensor(ds.basis),
                           {"train": cfg.to_dict(), "loss": dataclasses.asdict(cfg.loss), "steps": step,
                            "genders": contact["genders"], "guidance": {"contact_threshold": contact["wrist_threshold"]},
                            "rest_pelvis": rest_pelvis},
                           extra={"hand_contact_rest": contact["hand_contact_rest"]})
            else:
                save_model(out, released, stats, torch.as_tensor(ds.basis),
                           {"train": cfg.to_dict(), "steps": step, "rest_pelvis": rest_pelvis})
    if log:
        log.close()
    if ws > 1:
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()
    say(f"done: {step} steps in {(time.time() - t0) / 60:.1f} min; model in {out}")
    return out


def add_train_args(p) -> None:
    p.add_argument("--data", required=True, help="dataset folder (objects.json, clips/, split.json)")
    p.add_argument("--config", default="small", help="network preset: small, paper or tiny")
    p.add_argument("--out", required=True, help="run folder (checkpoints, log, model)")
    for name, typ in (("steps", int), ("batch", int), ("lr", float), ("seed", int), ("workers", int),
                      ("log_every", int), ("ckpt_every", int), ("val_every", int), ("stride", int), ("ema", float)):
        p.add_argument(f"--{name.replace('_', '-')}", type=typ, default=None)
    p.add_argument("--body", default=None, help="SMPL-X folder (default: the bundled free body)")
    p.add_argument("--no-bf16", action="store_true", help="train the network in float32 (default: bfloat16 "
                   "autocast on GPUs and on CPUs where it measures faster)")
    p.add_argument("--task", default="diffgrasp", help="diffgrasp, or a baseline stage: hands, body, body_fingers, "
                   "fingers (see baselines.py; L_diff only)")
    p.add_argument("--init", default=None, help="continue training a released model folder (weights, stats, step count; "
                   "new optimiser state); --steps counts from its step")
    for name in ("w_diff", "w_recon", "w_inter"):
        p.add_argument(f"--{name.replace('_', '-')}", type=float, default=None, help="loss weight (0 switches it off)")
    p.add_argument("--simple-recon", action="store_true", help="L_recon on every frame, not only hands in contact")
    p.add_argument("--no-part-pe", action="store_true", help="ablation: no part-wise positional encoding")


def config_from_args(a) -> TrainConfig:
    kw = {k: getattr(a, k) for k in ("steps", "batch", "lr", "seed", "workers", "log_every", "ckpt_every",
                                      "val_every", "stride", "ema") if getattr(a, k) is not None}
    loss = {k: getattr(a, k) for k in ("w_diff", "w_recon", "w_inter") if getattr(a, k) is not None}
    if a.simple_recon:
        loss["contact_aware"] = False
    return TrainConfig(data=a.data, out=a.out, preset=a.config, body=a.body, bf16=False if a.no_bf16 else None, init=a.init, task=a.task,
                       loss=LossConfig(**loss), net_overrides={"part_pe": False} if a.no_part_pe else None, **kw)
