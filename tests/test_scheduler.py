import math

import pytest
import torch

from diffgrasp_core.scheduler import DDPMScheduler, cosine_alpha_bar


def test_cosine_schedule_is_monotone():
    ab = cosine_alpha_bar(1000)
    assert ab.shape == (1000,) and ab[0] > 0.999 and ab[-1] < 1e-3
    assert (ab[1:] < ab[:-1]).all()


def test_add_noise_algebra():
    s = DDPMScheduler()
    g = torch.Generator().manual_seed(0)
    x0, eps = torch.randn(4, 30, 8, generator=g), torch.randn(4, 30, 8, generator=g)
    n = torch.tensor([0, 10, 500, 999])
    xn = s.add_noise(x0, eps, n)
    for i in range(4):
        ab = float(s.alpha_bar[n[i]])
        assert torch.allclose(xn[i], math.sqrt(ab) * x0[i] + math.sqrt(1 - ab) * eps[i], atol=1e-6)


def test_step_recovers_mean_of_the_ddpm_posterior():
    """With all N steps and eta = 1, the DDIM form is DDPM's posterior q(x_{n-1} | x_n, x0)."""
    s = DDPMScheduler()
    x0, xn = torch.randn(1000, 3, dtype=torch.float64), torch.randn(1000, 3, dtype=torch.float64)
    n = 400
    ab_t, ab_p = s.alpha_bar[n], s.alpha_bar[n - 1]
    beta = 1 - ab_t / ab_p
    mean = (ab_p.sqrt() * beta / (1 - ab_t)) * x0 + ((1 - beta).sqrt() * (1 - ab_p) / (1 - ab_t)) * xn
    out0 = s.step(x0, n, xn, eta=0.0)  # deterministic part differs: check eta=1 via its mean
    g = torch.Generator().manual_seed(1)
    samples = torch.stack([s.step(x0, n, xn, generator=g, eta=1.0) for _ in range(200)])
    assert torch.allclose(samples.mean(0), mean, atol=0.02)
    var = (1 - ab_p) / (1 - ab_t) * beta
    assert abs(float(samples.var(0).mean()) - float(var)) < 0.1 * float(var)
    assert out0.shape == xn.shape


@pytest.mark.parametrize("K,eta", [(1000, 1.0), (50, 1.0), (20, 0.0)])
def test_sampling_loop_with_oracle_denoiser_recovers_the_clean_sample(K, eta):
    s = DDPMScheduler()
    s.set_timesteps(K)
    assert len(s.timesteps) == K and s.timesteps[0] == 999 and s.timesteps[-1] == 0
    target = torch.randn(2, 30, 16, generator=torch.Generator().manual_seed(5))
    out = s.sample(lambda x, n: target, target.shape, generator=torch.Generator().manual_seed(0), eta=eta)
    assert torch.allclose(out, target, atol=1e-5)


def test_seeded_sampling_is_reproducible():
    s = DDPMScheduler()
    s.set_timesteps(10)
    f = lambda x, n: 0.5 * x  # noqa: E731
    a = s.sample(f, (1, 4), generator=torch.Generator().manual_seed(3))
    b = s.sample(f, (1, 4), generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)


def test_bad_arguments():
    with pytest.raises(ValueError, match="noise schedule"):
        DDPMScheduler(schedule="sigmoid")
    with pytest.raises(ValueError, match="sampling steps"):
        DDPMScheduler().set_timesteps(0)
