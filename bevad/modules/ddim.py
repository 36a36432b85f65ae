"""DDIM noise schedule and sampler for x0-predicting planners (the reference's diffusers settings).

Written here rather than taken from diffusers (not a dependency): the planner needs one schedule
(scaled-linear betas with a zero-terminal-SNR rescale), trailing timestep spacing, x0 prediction,
clipping and eta = 0, which is about a hundred lines. ``tests/modules/test_ddim.py`` checks it
against hand-computed values: the reference's timesteps (999, 499 for S = 2), the schedule's ends
(alpha_bar[T-1] = 0 exactly) and one DDIM update worked out from eq. (12).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

__all__ = ["DDIMScheduler", "dpm_solver_2m_coefficients"]


class DDIMScheduler:
    r"""DDIM (Song et al. 2021) with x0 prediction, as the BevAD planners use it.

    ==================  ======================  =================================================
    variable            paper symbol            meaning
    ==================  ======================  =================================================
    ``T``               :math:`T`               training timesteps (1000)
    ``t``               :math:`\tau`            a timestep index in ``[0, T)``
    ``betas[t]``        :math:`\beta_\tau`      per-step noise variance
    ``alphas_bar[t]``   :math:`\bar\alpha_\tau` :math:`\prod_{s\le\tau}(1-\beta_s)`, signal share
    ``x0``              :math:`\mathbf{x}_0`    clean (normalised) plan
    ``x_t``             :math:`\mathbf{x}_\tau` noised plan, eq. (sampling-noise) of the paper
    ``eps``             :math:`\epsilon`        unit Gaussian noise
    ``x0_hat``          :math:`f_\theta(\cdot)` the denoiser's x0 prediction
    ``S``               :math:`S`               sampling steps at inference (``S < T``)
    ==================  ======================  =================================================

    Schedule: ``betas = linspace(sqrt(beta_start), sqrt(beta_end), T) ** 2`` (diffusers'
    ``"scaled_linear"``), then rescaled so that the terminal SNR is zero (Lin et al. 2024, alg. 1):
    ``sqrt(alphas_bar)`` is shifted so its last value is 0 and scaled so its first is unchanged.
    ``alphas_bar[T-1] == 0`` exactly, so ``x_{T-1}`` is pure noise and the first sampling step sees
    no signal.

    Args:
        num_train_timesteps: T.
        beta_start: first beta before the rescale.
        beta_end: last beta before the rescale.
        rescale_zero_terminal_snr: apply the zero-terminal-SNR rescale.
        clip_sample: clip every x0 prediction to ``[-clip_sample, clip_sample]`` (``None`` = off);
            the plan normalisation maps the useful range to ``[-1, 1]``.

    Raises:
        ValueError: on a non-positive ``num_train_timesteps`` or betas outside ``(0, 1)``.

    Examples:
        >>> sched = DDIMScheduler()
        >>> sched.timesteps(2).tolist()
        [999, 499]
        >>> float(sched.alphas_bar[-1])
        0.0
    """

    def __init__(
        self,
        num_train_timesteps: int = 1000,
        beta_start: float = 1e-4,
        beta_end: float = 0.02,
        rescale_zero_terminal_snr: bool = True,
        clip_sample: float | None = 1.0,
    ):
        if num_train_timesteps <= 1:
            raise ValueError(f"num_train_timesteps must be > 1, got {num_train_timesteps!r}")
        if not (0.0 < beta_start < 1.0 and 0.0 < beta_end < 1.0):
            raise ValueError(
                f"betas must lie in (0, 1), got beta_start={beta_start!r}, beta_end={beta_end!r}"
            )
        self.num_train_timesteps = num_train_timesteps
        self.clip_sample = clip_sample
        betas = (
            torch.linspace(beta_start**0.5, beta_end**0.5, num_train_timesteps, dtype=torch.float64)
            ** 2
        )
        alphas_bar = torch.cumprod(1.0 - betas, 0)
        if rescale_zero_terminal_snr:
            alphas_bar = self._rescale_zero_terminal_snr(alphas_bar)
        self.alphas_bar = alphas_bar.float()
        self.betas = torch.cat([1 - alphas_bar[:1], 1 - alphas_bar[1:] / alphas_bar[:-1]]).float()

    @staticmethod
    def _rescale_zero_terminal_snr(alphas_bar: torch.Tensor) -> torch.Tensor:
        root = alphas_bar.sqrt()
        first, last = root[0].clone(), root[-1].clone()
        root = (root - last) * first / (first - last)
        out = root**2
        out[-1] = 0.0  # exact, not a rounding residue
        return out

    def timesteps(self, num_steps: int) -> torch.Tensor:
        """The S timesteps a sampler visits, in decreasing order ("trailing" spacing).

        Args:
            num_steps: S, between 1 and T.

        Returns:
            int64 ``[S]``: ``round(arange(T, 0, -T / S)) - 1``, e.g. ``[999, 499]`` for S = 2.

        Raises:
            ValueError: if ``num_steps`` is not in ``[1, T]``.
        """
        if not isinstance(num_steps, int) or not 1 <= num_steps <= self.num_train_timesteps:
            raise ValueError(
                f"num_steps must be an int in [1, {self.num_train_timesteps}], got {num_steps!r}"
            )
        ratio = self.num_train_timesteps / num_steps
        steps = torch.arange(self.num_train_timesteps, 0, -ratio, dtype=torch.float64)
        return steps.round().long() - 1

    def _alpha_bar(self, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """``alphas_bar[t]`` with ``t < 0`` meaning the clean end (alpha_bar = 1), broadcast."""
        table = self.alphas_bar.to(like.device)
        value = torch.where(t >= 0, table[t.clamp(min=0)], torch.ones((), device=like.device))
        return value.to(like.dtype).reshape(*t.shape, *([1] * (like.dim() - t.dim())))

    def add_noise(self, x0: torch.Tensor, eps: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Forward process, paper eq. (sampling-noise): ``sqrt(ab) x0 + sqrt(1 - ab) eps``.

        Args:
            x0: clean samples ``[B, ...]``.
            eps: unit noise, same shape.
            t: int64 ``[B]`` timesteps.

        Returns:
            ``x_t`` of the shape of ``x0``.
        """
        ab = self._alpha_bar(t, x0)
        return ab.sqrt() * x0 + (1 - ab).sqrt() * eps

    def step(
        self, x0_hat: torch.Tensor, t: torch.Tensor, x_t: torch.Tensor, t_prev: torch.Tensor
    ) -> torch.Tensor:
        """One deterministic DDIM update (eta = 0) from ``t`` to ``t_prev`` given an x0 guess.

        Args:
            x0_hat: predicted clean sample ``[B, ...]``.
            t: int64 ``[B]`` current timestep.
            x_t: current noisy sample.
            t_prev: int64 ``[B]`` next timestep (``-1`` = the clean end).

        Returns:
            ``x_{t_prev}`` of the shape of ``x_t``.
        """
        # 1. clip the x0 prediction to the normalised box (diffusers' clip_sample).
        if self.clip_sample is not None:
            x0_hat = x0_hat.clamp(-self.clip_sample, self.clip_sample)
        ab_t, ab_prev = self._alpha_bar(t, x_t), self._alpha_bar(t_prev, x_t)
        # 2. the noise implied by x_t and x0_hat: DDIM eq. (12)'s "predicted eps", inverted from
        #    eq. (4). At alpha_bar = 0 the sample is pure noise, so eps = x_t.
        eps = (x_t - ab_t.sqrt() * x0_hat) / (1 - ab_t).sqrt().clamp(min=1e-12)
        # 3. DDIM eq. (12) with sigma = 0 (eta = 0): "predicted x0" + "direction pointing to x_t".
        return ab_prev.sqrt() * x0_hat + (1 - ab_prev).sqrt() * eps

    @torch.no_grad()
    def sample(
        self,
        denoiser: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        noise: torch.Tensor,
        num_steps: int,
        *,
        solver: str = "ddim",
    ) -> torch.Tensor:
        """Denoise ``noise`` in S steps; the denoiser is called exactly S times.

        Args:
            denoiser: ``f(x_t [B, ...], t [B]) -> x0_hat [B, ...]``.
            noise: ``x_T`` ``[B, ...]``, unit Gaussian (or a fixed sample for repeatability).
            num_steps: S.

        Keyword Args:
            solver: ``"ddim"`` (eta = 0, the paper) or ``"dpm2m"`` (DPM-Solver++(2M), a second-order
                multistep update on the same timesteps that reuses the previous x0 prediction).

        Returns:
            The final clean prediction, clipped, of the shape of ``noise``.

        Raises:
            ValueError: on an unknown ``solver`` or a bad ``num_steps``.
        """
        if solver not in ("ddim", "dpm2m"):
            raise ValueError(f"solver must be 'ddim' or 'dpm2m', got {solver!r}")
        steps = self.timesteps(num_steps).tolist()
        batch = noise.shape[0]
        x_t = noise
        x0_hat = noise
        prev_x0: torch.Tensor | None = None
        prev_h: float | None = None
        for i, t in enumerate(steps):
            t_prev = steps[i + 1] if i + 1 < len(steps) else -1
            tt = torch.full((batch,), t, dtype=torch.long, device=noise.device)
            tp = torch.full((batch,), t_prev, dtype=torch.long, device=noise.device)
            x0_hat = denoiser(x_t, tt)
            if self.clip_sample is not None:
                x0_hat = x0_hat.clamp(-self.clip_sample, self.clip_sample)
            if solver == "ddim" or t_prev < 0:
                x_t = self.step(x0_hat, tt, x_t, tp)
            else:
                x_t, prev_h = self._dpm2m_step(x0_hat, prev_x0, prev_h, t, t_prev, x_t)
            prev_x0 = x0_hat
        return x0_hat

    def _dpm2m_step(self, x0_hat, prev_x0, prev_h, t, t_prev, x_t):
        lam_t, lam_s = self._lambda(t), self._lambda(t_prev)
        h = lam_s - lam_t
        d = x0_hat
        if prev_x0 is not None and prev_h is not None and torch.isfinite(torch.tensor(lam_t)):
            c0, c1 = dpm_solver_2m_coefficients(h, prev_h)
            d = c0 * x0_hat + c1 * prev_x0
        ab_t, ab_s = float(self.alphas_bar[t]), float(self.alphas_bar[t_prev])
        sigma_t, sigma_s = (1 - ab_t) ** 0.5, (1 - ab_s) ** 0.5
        # DPM-Solver++ eq. (9)/(10): x_s = sigma_s / sigma_t x_t - alpha_s (e^{-h} - 1) D.
        x_s = (sigma_s / sigma_t) * x_t + ab_s**0.5 * (1 - torch.exp(torch.tensor(-h))) * d
        return x_s, h

    def _lambda(self, t: int) -> float:
        """Half log-SNR, ``log(alpha / sigma)``; ``-inf`` at the zero-SNR end."""
        ab = float(self.alphas_bar[t])
        if ab <= 0.0:
            return float("-inf")
        return 0.5 * (torch.log(torch.tensor(ab)) - torch.log(torch.tensor(1 - ab))).item()


def dpm_solver_2m_coefficients(h: float, h_prev: float) -> tuple[float, float]:
    """Weights of the current and previous x0 predictions in DPM-Solver++(2M).

    Args:
        h: log-SNR step of this update.
        h_prev: log-SNR step of the previous update.

    Returns:
        ``(1 + 1 / (2 r), -1 / (2 r))`` with ``r = h_prev / h``.
    """
    r = h_prev / h
    return 1.0 + 1.0 / (2.0 * r), -1.0 / (2.0 * r)
