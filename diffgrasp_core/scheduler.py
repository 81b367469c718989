"""DDPM noise schedule and sampler steps (no network code here), in the style of diffusers'
``scheduling_ddpm``: ``add_noise``, ``set_timesteps``, ``step``.

The model predicts x0. ``step`` uses the DDIM update with ``eta`` (Song et al. 2021): with
``eta=1`` and all N steps it is exactly the DDPM ancestral step with the posterior variance
beta_tilde; with K < N respaced steps and ``eta=1`` it is DDPM on the respaced chain
(Nichol & Dhariwal 2021); ``eta=0`` is deterministic DDIM.
"""
from __future__ import annotations

import math

import torch


def cosine_alpha_bar(N: int, s: float = 0.008) -> torch.Tensor:
    """alpha_bar_n for n = 0..N-1 (Nichol & Dhariwal 2021), betas clipped at 0.999."""
    f = lambda t: math.cos((t / N + s) / (1 + s) * math.pi / 2) ** 2  # noqa: E731
    betas = torch.tensor([min(1 - f(i + 1) / f(i), 0.999) for i in range(N)], dtype=torch.float64)
    return torch.cumprod(1 - betas, 0)


class DDPMScheduler:
    def __init__(self, num_train_timesteps: int = 1000, schedule: str = "cosine"):
        if schedule == "cosine":
            self.alpha_bar = cosine_alpha_bar(num_train_timesteps)
        elif schedule == "linear":
            betas = torch.linspace(1e-4, 0.02, num_train_timesteps, dtype=torch.float64)
            self.alpha_bar = torch.cumprod(1 - betas, 0)
        else:
            raise ValueError(f"unknown noise schedule {schedule!r}: use 'cosine' or 'linear'")
        self.N = num_train_timesteps
        self.timesteps = torch.arange(self.N - 1, -1, -1)

    def _coef(self, n: torch.Tensor, like: torch.Tensor):
        """sqrt(ab_n) and sqrt(1 - ab_n), computed in float64 (1 - ab loses digits in float32
        near n = 0), shaped to broadcast against ``like``."""
        ab = self.alpha_bar[n.cpu().long()]
        shape = ab.shape + (1,) * (like.ndim - ab.ndim)
        cast = lambda a: a.to(device=like.device, dtype=like.dtype).reshape(shape)  # noqa: E731
        return cast(ab.sqrt()), cast((1 - ab).sqrt())

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        """q(x_n | x0) = sqrt(ab_n) x0 + sqrt(1 - ab_n) noise; n (B,) integer steps."""
        a, b = self._coef(n, x0)
        return a * x0 + b * noise

    def set_timesteps(self, K: int) -> torch.Tensor:
        """Use K evenly spaced steps (descending, from N-1 down to 0)."""
        if not 1 <= K <= self.N:
            raise ValueError(f"number of sampling steps must be in 1..{self.N}, got {K}")
        self.timesteps = torch.unique(torch.linspace(self.N - 1, 0, K).round().long()).flip(0)
        return self.timesteps

    def previous_timestep(self, n: int) -> int:
        ts = self.timesteps.tolist()
        i = ts.index(int(n))
        return ts[i + 1] if i + 1 < len(ts) else -1

    def step(self, x0_pred: torch.Tensor, n: int, x_n: torch.Tensor, generator: torch.Generator | None = None,
             eta: float = 1.0, noise: torch.Tensor | None = None) -> torch.Tensor:
        """x_n -> x_prev given the model's x0 at step n (an element of ``timesteps``); ``noise``
        (shaped like x_n) instead of drawing from ``generator`` (e.g. one stream per candidate)."""
        prev = self.previous_timestep(n)
        ab_t = float(self.alpha_bar[n])
        ab_p = float(self.alpha_bar[prev]) if prev >= 0 else 1.0
        eps = (x_n - math.sqrt(ab_t) * x0_pred) / math.sqrt(1 - ab_t)
        var = eta**2 * (1 - ab_p) / (1 - ab_t) * (1 - ab_t / ab_p)
        var = max(var, 0.0)
        out = math.sqrt(ab_p) * x0_pred + math.sqrt(max(1 - ab_p - var, 0.0)) * eps
        if var > 0:
            z = noise if noise is not None else torch.randn(x_n.shape, generator=generator, dtype=x_n.dtype,
                                                            device=x_n.device)
            out = out + math.sqrt(var) * z
        return out

    def sample(self, model_x0, shape, generator: torch.Generator | None = None, eta: float = 1.0,
               dtype=torch.float32, device="cpu", callback=None) -> torch.Tensor:
        """A plain sampling loop: model_x0(x_n, n_tensor) -> x0_hat. ``callback(i, n, x0, x_n)``
        returns the x0 to use (the guidance hook) (the guidance hook)."""
        x = torch.randn(shape, generator=generator, dtype=dtype, device=device)
        for i, n in enumerate(self.timesteps.tolist()):
            x0 = model_x0(x, torch.full((shape[0],), n, dtype=torch.long, device=device))
            if callback is not None:
                x0 = callback(i, n, x0, x)
            x = self.step(x0, n, x, generator=generator, eta=eta)
        return x
