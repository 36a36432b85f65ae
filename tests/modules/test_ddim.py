"""DDIM schedule and sampler: schedule ends, timesteps, call counts, repeatability."""

import pytest
import torch

from bevad.modules.ddim import DDIMScheduler


def test_zero_terminal_snr_ends_at_zero_exactly():
    sched = DDIMScheduler()
    assert sched.alphas_bar[-1].item() == 0.0
    assert sched.betas[-1].item() == pytest.approx(1.0)
    # the rescale keeps the first alpha_bar: 1 - beta_start
    assert sched.alphas_bar[0].item() == pytest.approx(1 - 1e-4, abs=1e-7)
    assert bool((sched.alphas_bar.diff() < 0).all())


def test_scaled_linear_betas_without_rescale():
    sched = DDIMScheduler(rescale_zero_terminal_snr=False)
    # scaled_linear: linspace of sqrt(beta), squared; the middle value by hand
    mid = ((1e-4**0.5 + 0.02**0.5) / 2) ** 2
    betas = sched.betas
    assert betas[0].item() == pytest.approx(1e-4, rel=1e-4)
    assert betas[-1].item() == pytest.approx(0.02, rel=1e-4)
    assert ((betas[499] + betas[500]) / 2).item() == pytest.approx(mid, rel=1e-3)
    assert sched.alphas_bar[-1].item() > 0


@pytest.mark.parametrize(
    ("steps", "expected"),
    [(1, [999]), (2, [999, 499]), (5, [999, 799, 599, 399, 199]), (4, [999, 749, 499, 249])],
)
def test_trailing_timesteps(steps, expected):
    assert DDIMScheduler().timesteps(steps).tolist() == expected


def test_bad_steps_and_betas_raise():
    with pytest.raises(ValueError, match="num_steps must be an int in"):
        DDIMScheduler().timesteps(0)
    with pytest.raises(ValueError, match="betas must lie in"):
        DDIMScheduler(beta_end=1.5)
    with pytest.raises(ValueError, match="solver must be"):
        DDIMScheduler().sample(lambda x, t: x, torch.zeros(1, 2), 2, solver="euler")


@pytest.mark.parametrize("steps", [2, 5, 10])
def test_sampler_calls_denoiser_s_times_and_is_repeatable(steps):
    sched = DDIMScheduler()
    calls = []

    def denoiser(x_t, t):
        calls.append(t[0].item())
        return torch.tanh(x_t) * 0.5

    noise = torch.randn(3, 8, generator=torch.Generator().manual_seed(1))
    a = sched.sample(denoiser, noise, steps)
    assert len(calls) == steps
    assert calls == sched.timesteps(steps).tolist()
    b = sched.sample(denoiser, noise, steps)
    assert torch.equal(a, b)


def test_perfect_denoiser_recovers_x0_and_clips():
    sched = DDIMScheduler()
    x0 = torch.tensor([[0.3, -0.7, 2.0]])
    out = sched.sample(lambda x, t: x0.expand_as(x), torch.randn(1, 3), 5)
    assert torch.allclose(out, torch.tensor([[0.3, -0.7, 1.0]]))  # clipped to [-1, 1]


def test_step_matches_ddim_equation_by_hand():
    sched = DDIMScheduler()
    x_t, x0 = torch.tensor([[0.8]]), torch.tensor([[0.2]])
    t, tp = torch.tensor([600]), torch.tensor([300])
    ab_t, ab_p = sched.alphas_bar[600].item(), sched.alphas_bar[300].item()
    eps = (0.8 - ab_t**0.5 * 0.2) / (1 - ab_t) ** 0.5
    expected = ab_p**0.5 * 0.2 + (1 - ab_p) ** 0.5 * eps
    assert sched.step(x0, t, x_t, tp).item() == pytest.approx(expected, rel=1e-5)
    # to the clean end (t_prev = -1) the update returns x0 itself
    assert sched.step(x0, t, x_t, torch.tensor([-1])).item() == pytest.approx(0.2, abs=1e-6)


def test_add_noise_at_terminal_step_is_pure_noise():
    sched = DDIMScheduler()
    x0, eps = torch.ones(2, 4), torch.randn(2, 4, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(sched.add_noise(x0, eps, torch.tensor([999, 999])), eps)
    assert torch.allclose(
        sched.add_noise(x0, eps, torch.tensor([0, 0])),
        x0,
        atol=0.01 * eps.abs().max().item() + 1e-4,
    )


def test_dpm2m_solver_calls_s_times_and_recovers_constant_x0():
    sched = DDIMScheduler()
    x0 = torch.full((2, 3), 0.4)
    calls = []

    def denoiser(x_t, t):
        calls.append(int(t[0]))
        return x0

    out = sched.sample(denoiser, torch.randn(2, 3), 5, solver="dpm2m")
    assert len(calls) == 5
    assert torch.allclose(out, x0)
