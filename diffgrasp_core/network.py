"""The DiffGrasp network: condition encoder + transformer-decoder denoiser predicting x0.

It knows nothing of noise schedules (scheduler.py does): it maps (x_n, n, conditions) -> x0_hat.
Conditions per frame t: W_t (object motion), V_t (BPS), S_id (identity, per clip, repeated per
frame). Each part has its own MLP to ``cond_dim`` (256 as the paper), plus a part-wise
positional code PE^p and a frame-wise code PE^f, giving 3 tokens per frame (3T tokens), encoded
by a transformer encoder. The denoiser embeds the noisy motion tokens (+ PE^f + the diffusion
step's embedding), self-attends over the T frames and cross-attends to the encoded conditions.
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass

import torch
from torch import nn

from .representation import ID_DIM, MOTION_DIM, OBJ_DIM

_MAX_SIZE = 65536  # no size in a network config beyond this (a typo must not allocate terabytes)


@dataclass(frozen=True)
class NetworkConfig:
    frames: int = 30
    motion_dim: int = MOTION_DIM
    obj_dim: int = OBJ_DIM
    n_basis: int = 1024
    id_dim: int = ID_DIM
    cond_dim: int = 256  # the condition MLPs' output (paper: 256)
    d_model: int = 256
    heads: int = 4
    ff: int = 512
    enc_layers: int = 4
    dec_layers: int = 4
    dropout: float = 0.1
    part_pe: bool = True  # PE^p, switchable for the paper's ablation
    # condition parts, one token per frame each: "obj" (W_t), "bps" (V_t), "ident" (S_id), and
    # "hands" (both wrists' positions, hands_dim per frame: the OMOMO baselines' second stage)
    conditions: tuple = ("obj", "bps", "ident")
    hands_dim: int = 6
    max_steps: int = 1000  # diffusion steps the step embedding is built for

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "NetworkConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown network config option(s): {', '.join(sorted(unknown))}")
        d = dict(d)
        if "conditions" in d:
            d["conditions"] = tuple(d["conditions"])
            bad = set(d["conditions"]) - set(CONDITION_PARTS)
            if bad or not d["conditions"]:
                raise ValueError(f"network conditions must be some of {', '.join(CONDITION_PARTS)}, got {d['conditions']}")
        for f in dataclasses.fields(cls):  # each value of its field's type and in a sane range
            if f.name not in d or f.name == "conditions":
                continue
            v, default = d[f.name], f.default
            if isinstance(default, bool):
                if not isinstance(v, bool):
                    raise ValueError(f"network config {f.name} must be true or false, got {v!r}")
            elif isinstance(default, int):
                if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= _MAX_SIZE:
                    raise ValueError(f"network config {f.name} must be a whole number in 1..{_MAX_SIZE}, got {v!r}")
            elif isinstance(default, float):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v < 1.0:
                    raise ValueError(f"network config {f.name} must be a number in [0, 1), got {v!r}")
        cfg = cls(**d)
        if cfg.d_model % cfg.heads:
            raise ValueError(f"network config d_model ({cfg.d_model}) must be a multiple of heads ({cfg.heads})")
        return cfg

    @classmethod
    def preset(cls, name: str, **overrides) -> "NetworkConfig":
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}: use one of {', '.join(PRESETS)}")
        return dataclasses.replace(PRESETS[name], **overrides)


CONDITION_PARTS = ("obj", "bps", "ident", "hands")

PRESETS = {
    # the authors' release: d 512, 8 heads, ff 1024, 8 + 8 layers
    "paper": NetworkConfig(d_model=512, heads=8, ff=1024, enc_layers=8, dec_layers=8),
    # for CPU training
    "small": NetworkConfig(d_model=256, heads=4, ff=512, enc_layers=4, dec_layers=4),
    # one stage of the OMOMO baselines (baselines.py): small with 2 + 2 layers, 4.6-4.8 M per stage;
    # OMOMO's two stages 9.4 M, OMOMO-V3's three 14.2 M against our 7.5 M (the paper: 23.5 M and
    # 36.2 M against 33.0 M): each stage carries the condition embedding (the BPS MLP alone is
    # 1.7 M), so the baselines come out larger than in the paper, in their favour
    "stage_small": NetworkConfig(d_model=256, heads=4, ff=512, enc_layers=2, dec_layers=2),
    # for tests
    "tiny": NetworkConfig(d_model=64, heads=2, ff=128, enc_layers=1, dec_layers=1, cond_dim=64, dropout=0.0),
}


def sinusoidal(positions: torch.Tensor, dim: int) -> torch.Tensor:
    """(...,) positions -> (..., dim) sin/cos codes (Vaswani et al.)."""
    half = dim // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=positions.device) / half)
    a = positions.float()[..., None] * freq
    return torch.cat([a.sin(), a.cos()], -1)


def _mlp(i: int, h: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, h), nn.SiLU(), nn.Linear(h, o))


class DiffGraspNet(nn.Module):
    def __init__(self, cfg: NetworkConfig):
        super().__init__()
        self.cfg = cfg
        c, d = cfg.cond_dim, cfg.d_model
        parts = cfg.conditions
        self.obj_mlp = _mlp(cfg.obj_dim, c, c) if "obj" in parts else None
        self.bps_mlp = nn.Sequential(nn.Linear(cfg.n_basis * 3, 2 * c), nn.SiLU(), nn.Linear(2 * c, c)) if "bps" in parts else None
        self.id_mlp = _mlp(cfg.id_dim, c, c) if "ident" in parts else None
        self.hands_mlp = _mlp(cfg.hands_dim, c, c) if "hands" in parts else None
        self.part_pe = nn.Parameter(torch.randn(len(parts), c) * 0.02) if cfg.part_pe else None
        self.register_buffer("frame_pe_c", sinusoidal(torch.arange(cfg.frames), c), persistent=False)
        self.cond_proj = nn.Linear(c, d)
        enc = nn.TransformerEncoderLayer(d, cfg.heads, cfg.ff, cfg.dropout, activation="gelu", batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(enc, cfg.enc_layers, enable_nested_tensor=False)
        self.motion_in = nn.Linear(cfg.motion_dim, d)
        self.register_buffer("frame_pe_d", sinusoidal(torch.arange(cfg.frames), d), persistent=False)
        self.step_mlp = _mlp(d, d, d)
        dec = nn.TransformerDecoderLayer(d, cfg.heads, cfg.ff, cfg.dropout, activation="gelu", batch_first=True, norm_first=True)
        self.decoder = nn.TransformerDecoder(dec, cfg.dec_layers)
        self.out_norm = nn.LayerNorm(d)
        self.motion_out = nn.Linear(d, cfg.motion_dim)

    def encode(self, obj: torch.Tensor, bps: torch.Tensor, ident: torch.Tensor | None,
               hands: torch.Tensor | None = None) -> torch.Tensor:
        """obj (B, T, OBJ_DIM), bps (B, T, n_basis, 3), ident (B, ID_DIM), hands (B, T, hands_dim),
        all normalised (those the config's ``conditions`` do not name may be None)
        -> memory (B, P T, d_model) for P condition parts. Run once per sample; the denoiser
        reuses it every step."""
        B, T = obj.shape[:2]
        make = {"obj": lambda: self.obj_mlp(obj), "bps": lambda: self.bps_mlp(bps.flatten(-2)),
                "ident": lambda: self.id_mlp(ident)[:, None].expand(B, T, -1), "hands": lambda: self.hands_mlp(hands)}
        parts = [make[p]() for p in self.cfg.conditions]
        tokens = torch.stack(parts, 2)  # (B, T, P, c)
        if self.part_pe is not None:
            tokens = tokens + self.part_pe
        tokens = tokens + self.frame_pe_c[:T, None, :]
        return self.encoder(self.cond_proj(tokens.reshape(B, T * len(parts), -1)))

    def denoise(self, x_n: torch.Tensor, n: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        """x_n (B, T, MOTION_DIM) noisy normalised motion, n (B,) diffusion steps,
        memory (B, 3T, d) -> x0_hat (B, T, MOTION_DIM)."""
        T = x_n.shape[1]
        h = self.motion_in(x_n) + self.frame_pe_d[:T] + self.step_mlp(sinusoidal(n, self.cfg.d_model).to(x_n.dtype))[:, None]
        return self.motion_out(self.out_norm(self.decoder(h, memory)))

    # --- sampling with cached cross-attention keys/values (eval only; same result as denoise) ---
    def memory_kv(self, memory: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per decoder layer, the cross-attention keys and values of the encoded conditions
        (B, heads, 3T, d/heads): they do not change over the sampling steps, so compute them once."""
        d, H = self.cfg.d_model, self.cfg.heads
        B, M, _ = memory.shape
        out = []
        for layer in self.decoder.layers:
            W, b = layer.multihead_attn.in_proj_weight, layer.multihead_attn.in_proj_bias
            k = nn.functional.linear(memory, W[d:2 * d], b[d:2 * d]).view(B, M, H, d // H).transpose(1, 2)
            v = nn.functional.linear(memory, W[2 * d:], b[2 * d:]).view(B, M, H, d // H).transpose(1, 2)
            out.append((k, v))
        return out

    def denoise_cached(self, x_n: torch.Tensor, n: torch.Tensor, kv) -> torch.Tensor:
        """``denoise`` with ``memory_kv``'s keys/values (the norm-first decoder layer written out)."""
        B, T = x_n.shape[:2]
        d, H = self.cfg.d_model, self.cfg.heads
        h = self.motion_in(x_n) + self.frame_pe_d[:T] + self.step_mlp(sinusoidal(n, d).to(x_n.dtype))[:, None]
        for layer, (k, v) in zip(self.decoder.layers, kv):
            h = h + layer._sa_block(layer.norm1(h), None, None, False)
            W, b = layer.multihead_attn.in_proj_weight, layer.multihead_attn.in_proj_bias
            q = nn.functional.linear(layer.norm2(h), W[:d], b[:d]).view(B, T, H, d // H).transpose(1, 2)
            a = nn.functional.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(B, T, d)
            h = h + layer.dropout2(layer.multihead_attn.out_proj(a))
            h = h + layer._ff_block(layer.norm3(h))
        return self.motion_out(self.out_norm(h))

    def forward(self, x_n, n, obj, bps, ident, hands=None):
        return self.denoise(x_n, n, self.encode(obj, bps, ident, hands))

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
