"""Weights in one place: safetensors + JSON config + normalisation stats + BPS basis. No pickle.

A model folder holds ``config.json`` ({"network": NetworkConfig, "train": ..., "loss": ...}),
``model.safetensors`` (network weights), ``stats.safetensors`` (NormStats + ``bps_basis``).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch

from .network import DiffGraspNet, NetworkConfig
from .representation import NormStats


class CheckpointError(ValueError):
    """A model folder is missing files or does not match the network it describes."""


@dataclass
class LoadedModel:
    net: DiffGraspNet
    stats: NormStats
    basis: torch.Tensor  # (n_basis, 3)
    config: dict
    path: Path
    extra: dict = None  # optional arrays saved with the stats (e.g. hand_contact_rest (2, K, 3))


def save_model(folder: str | Path, net: torch.nn.Module, stats: NormStats, basis: torch.Tensor, config: dict,
               dtype: torch.dtype | None = None, extra: dict | None = None) -> Path:
    from safetensors.torch import save_file

    f = Path(folder)
    f.mkdir(parents=True, exist_ok=True)
    net = getattr(net, "module", net)  # unwrap DDP
    sd = {k: (v.to(dtype) if dtype is not None and v.is_floating_point() else v).detach().contiguous().cpu()
          for k, v in net.state_dict().items()}
    cfg = dict(config)
    cfg["network"] = json.loads(net.cfg.to_json())
    tmp = f / "model.safetensors.tmp"
    save_file(sd, str(tmp))
    tmp.replace(f / "model.safetensors")
    st = stats.state_dict()
    st["bps_basis"] = torch.as_tensor(basis, dtype=torch.float32).contiguous()
    for k, v in (extra or {}).items():
        st[k] = torch.as_tensor(v, dtype=torch.float32).contiguous()
    save_file(st, str(f / "stats.safetensors"))
    (f / "config.json").write_text(json.dumps(cfg, indent=1, sort_keys=True))
    return f


def load_model(folder: str | Path, device: str | torch.device = "cpu") -> LoadedModel:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    f = Path(folder)
    for name in ("config.json", "model.safetensors", "stats.safetensors"):
        if not (f / name).is_file():
            raise CheckpointError(f"model folder {f} has no {name} (a model folder holds config.json, "
                                  "model.safetensors and stats.safetensors)")
    try:
        config = json.loads((f / "config.json").read_text())
        cfg = NetworkConfig.from_dict(config["network"])
    except (ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"{f / 'config.json'}: not a valid model config ({e})") from e
    try:
        sd = load_file(str(f / "model.safetensors"))
        st = load_file(str(f / "stats.safetensors"))
    except (SafetensorError, OSError) as e:
        raise CheckpointError(f"{f}: weights could not be read ({e})") from e
    with torch.device("meta"):  # shapes first, nothing allocated: a config that does not fit its weights
        want = DiffGraspNet(cfg).state_dict()  # is refused before a network of its size is built
    missing = sorted(set(want) - set(sd))
    unexpected = sorted(set(sd) - set(want))
    wrong = [f"{k} {tuple(sd[k].shape)} vs {tuple(want[k].shape)}" for k in want if k in sd and sd[k].shape != want[k].shape]
    if missing or unexpected or wrong:
        raise CheckpointError(f"{f / 'model.safetensors'} does not match its config: missing {missing[:4]}, "
                              f"unexpected {unexpected[:4]}, wrong shapes {wrong[:4]}")
    net = DiffGraspNet(cfg)
    net.load_state_dict({k: v.to(want[k].dtype) for k, v in sd.items()})
    try:
        stats = NormStats.from_state_dict(st)
    except ValueError as e:
        raise CheckpointError(f"{f / 'stats.safetensors'}: {e}") from e
    if stats.motion_mean.shape[0] != cfg.motion_dim:
        raise CheckpointError(f"{f / 'stats.safetensors'}: motion stats of size {stats.motion_mean.shape[0]} for a "
                              f"network with {cfg.motion_dim} outputs")
    if "bps_basis" not in st or tuple(st["bps_basis"].shape) != (cfg.n_basis, 3):
        raise CheckpointError(f"{f / 'stats.safetensors'}: bps_basis missing or not ({cfg.n_basis}, 3)")
    extra = {k: v.to(device) for k, v in st.items() if k != "bps_basis" and k not in stats.state_dict()}
    return LoadedModel(net.to(device).eval(), stats.to(device), st["bps_basis"].to(device), config, f, extra)
