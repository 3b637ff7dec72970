"""A small DDPM over level tensors, with a DDIM sampler that takes a guidance gradient.

ADD's generator (docs/curriculum.md, "ADD") is a DDPM with a linear beta schedule, trained to
predict the noise, and sampled with deterministic DDIM over a respaced subset of the steps.
Guidance enters as a score correction: the predicted noise becomes
``eps - sqrt(1 - alpha_bar_t) * weight * grad``, where ``grad`` is the gradient of what the
sampler should increase (ADD: the critic's regret) at the noisy sample.

This module knows nothing about mazes, terrains or critics: it works on ``float[B, *shape]``
tensors in ``[-1, 1]`` (:mod:`traced_rl.curriculum.add_codecs` makes them: ``[B, C, h, w]`` maze
images for :class:`Denoiser`, ``[B, D]`` parameter vectors for :class:`VectorDenoiser`) and takes
the guidance as a callable.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import nn

__all__ = ["NoiseSchedule", "Denoiser", "VectorDenoiser", "LevelDiffusion", "timestep_embedding"]

# (x_t float[B, *shape], t int64[B]) -> d(objective summed over the batch)/d x_t, same shape as x_t
Guidance = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class NoiseSchedule:
    """The linear beta schedule and its cumulative products.

    With ``beta_start`` / ``beta_end`` left ``None`` it is the DDPM one, scaled to ``steps``
    (``1e-4 * 1000 / steps`` to ``0.02 * 1000 / steps``), as the official code uses.

    Attributes:
        betas: ``float64[T]``.
        alpha_bar: ``float64[T]``, ``prod_{s <= t} (1 - beta_s)``; index ``t`` is step ``t + 1``
            of the forward process, so ``alpha_bar[0] = 1 - beta_0``.
    """

    def __init__(self, steps: int = 1000, beta_start: float | None = None, beta_end: float | None = None):
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        scale = 1000.0 / steps
        beta_start = scale * 1e-4 if beta_start is None else beta_start
        beta_end = scale * 0.02 if beta_end is None else beta_end
        self.betas = torch.linspace(beta_start, beta_end, steps, dtype=torch.float64)
        if not ((self.betas > 0) & (self.betas < 1)).all():
            raise ValueError(f"betas must lie in (0, 1), got [{beta_start}, {beta_end}] over {steps} steps")
        self.steps = steps
        self.alpha_bar = torch.cumprod(1 - self.betas, 0)

    def q_sample(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """``x_t = sqrt(alpha_bar_t) x0 + sqrt(1 - alpha_bar_t) noise``; ``x0``, ``noise``: ``[B, ...]``, ``t``: ``int64[B]``."""
        ab = self.alpha_bar.to(x0.device)[t].float().view(-1, *([1] * (x0.dim() - 1)))
        return ab.sqrt() * x0 + (1 - ab).sqrt() * noise

    def ddim_steps(self, num: int) -> torch.Tensor:
        """The respaced timesteps ``int64[num]``, ascending: every ``T // num``-th from 0 (``ddimN``)."""
        if not 1 <= num <= self.steps:
            raise ValueError(f"sampling steps must be in [1, {self.steps}], got {num}")
        return torch.arange(0, self.steps, self.steps // num)[:num]


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding ``float[B, dim]`` of timesteps ``t`` (``int64[B]``); ``dim`` even."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device) / half)
    args = t.float().unsqueeze(-1) * freqs
    return torch.cat([args.cos(), args.sin()], -1)


class Denoiser(nn.Module):
    """A small time-conditioned conv net predicting the noise, ``[B, C, h, w] -> [B, C, h, w]``.

    ``depth`` 3x3 conv layers of ``hidden`` channels (SiLU), the time embedding added after the
    first. Much smaller than the official UNet (128 channels, 3 res blocks, attention): the
    interior is 13x13 and this trains on a CPU.

    With ``global_context`` every layer but the last also adds a linear map of its features'
    spatial mean and max to every cell: what the UNet's attention and downsampling give it, a
    view of the whole level. Without it the cells decide the wall density from a 9x9
    neighbourhood each, and the samples' wall counts come out far narrower than the data's
    (docs/curriculum.md, ADD: p10-p90 20-37 walls against DR's 6-54).
    """

    def __init__(self, channels: int, hidden: int = 64, depth: int = 3, time_dim: int = 64,
                 global_context: bool = True):
        super().__init__()
        if depth < 2:
            raise ValueError(f"depth must be >= 2, got {depth}")
        self.time_dim, self.global_context = time_dim, bool(global_context)
        self.time_mlp = nn.Sequential(nn.Linear(time_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden))
        self.inp = nn.Conv2d(channels, hidden, 3, padding=1)
        self.body = nn.ModuleList(nn.Conv2d(hidden, hidden, 3, padding=1) for _ in range(depth - 2))
        self.context = nn.ModuleList(nn.Linear(2 * hidden, hidden) for _ in range(depth - 1)) \
            if self.global_context else None
        self.out = nn.Conv2d(hidden, channels, 3, padding=1)
        self.act = nn.SiLU()

    def _mix(self, h: torch.Tensor, i: int) -> torch.Tensor:
        if self.context is None:
            return h
        pooled = torch.cat([h.mean((-2, -1)), h.amax((-2, -1))], -1)  # [B, 2 * hidden]
        return h + self.context[i](pooled)[:, :, None, None]

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``x``: ``float[B, C, h, w]``, ``t``: ``int64[B]`` -> predicted noise ``float[B, C, h, w]``."""
        h = self.inp(x) + self.time_mlp(timestep_embedding(t, self.time_dim))[:, :, None, None]
        h = self._mix(self.act(h), 0)
        for i, conv in enumerate(self.body, 1):
            h = self._mix(self.act(conv(h)) + h, i)
        return self.out(h)


class VectorDenoiser(nn.Module):
    """A small time-conditioned MLP predicting the noise of parameter vectors, ``[B, D] -> [B, D]``.

    ``depth`` SiLU layers of ``hidden`` units, each adding its own projection of the time
    embedding (the official BipedalWalker generator is such an MLP over the 8 terrain
    parameters, 256 units wide), residual from the second layer on; a linear output layer.
    """

    def __init__(self, dim: int, hidden: int = 128, depth: int = 3, time_dim: int = 64):
        super().__init__()
        if depth < 1 or dim < 1:
            raise ValueError(f"need dim >= 1 and depth >= 1, got dim {dim}, depth {depth}")
        self.dim, self.hidden, self.time_dim = dim, hidden, time_dim
        self.time_mlp = nn.Sequential(nn.Linear(time_dim, hidden), nn.SiLU())
        self.inp = nn.Linear(dim, hidden)
        self.layers = nn.ModuleList(nn.Linear(hidden, hidden) for _ in range(depth - 1))
        self.time_proj = nn.ModuleList(nn.Linear(hidden, hidden) for _ in range(depth))
        self.out = nn.Linear(hidden, dim)
        self.act = nn.SiLU()

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``x``: ``float[B, D]``, ``t``: ``int64[B]`` -> predicted noise ``float[B, D]``."""
        temb = self.time_mlp(timestep_embedding(t, self.time_dim))
        h = self.act(self.inp(x) + self.time_proj[0](temb))
        for layer, proj in zip(self.layers, self.time_proj[1:], strict=True):
            h = h + self.act(layer(h) + proj(temb))
        return self.out(h)


class LevelDiffusion(nn.Module):
    """A denoiser and its schedule: the training loss and the (guided) DDIM sampler.

    Args:
        shape: one sample's shape, ``(C, h, w)`` (maze images) or ``(D,)`` (parameter vectors).
        schedule: the forward process (default: 1000 linear steps).
        denoiser: predicts the noise (default: :class:`Denoiser` on ``C`` channels).
        sample_steps: DDIM steps when sampling (the official maze config uses 50).
    """

    def __init__(
        self,
        shape: tuple[int, ...],
        schedule: NoiseSchedule | None = None,
        denoiser: nn.Module | None = None,
        sample_steps: int = 50,
    ):
        super().__init__()
        self.shape = tuple(shape)
        self.schedule = NoiseSchedule() if schedule is None else schedule
        if denoiser is None:
            denoiser = Denoiser(shape[0]) if len(shape) == 3 else VectorDenoiser(shape[0])
        self.denoiser = denoiser
        self.sample_steps = sample_steps
        self.schedule.ddim_steps(sample_steps)  # validates

    def loss(self, x0: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Mean squared error of the predicted noise at uniform random timesteps (a scalar).

        Args:
            x0: ``float[B, *shape]`` clean samples in ``[-1, 1]``.
            generator: draws the timesteps and the noise.
        """
        b = x0.shape[0]
        t = torch.randint(0, self.schedule.steps, (b,), generator=generator, device=x0.device)
        noise = torch.randn(x0.shape, generator=generator, device=x0.device)
        x_t = self.schedule.q_sample(x0, t, noise)
        return (self.denoiser(x_t, t) - noise).pow(2).mean()

    def sample(
        self,
        n: int,
        generator: torch.Generator | None = None,
        guidance: Guidance | None = None,
        weight: float = 0.0,
        device: torch.device | str = "cpu",
    ) -> torch.Tensor:
        """Deterministic DDIM (eta = 0) from ``N(0, I)``, optionally guided.

        At each kept step ``t`` (descending): predict ``eps``, form ``x0 = (x_t - sqrt(1 - ab) eps)
        / sqrt(ab)`` clipped to ``[-1, 1]``, re-derive ``eps`` from the clipped ``x0``; with
        guidance, ``eps -= sqrt(1 - ab) * weight * guidance(x_t, t)``; ``x0`` is re-derived
        from ``eps`` (unclipped, as in the official sampler; also without guidance); then
        ``x_prev = sqrt(ab_prev) x0 + sqrt(1 - ab_prev) eps`` (``ab_prev = 1`` after the last step).

        Returns:
            ``float[n, *shape]``; only the initial noise uses ``generator``, so a guided and an
            unguided call with the same seed start from the same noise.
        """
        x = torch.randn((n, *self.shape), generator=generator, device=device)
        steps = self.schedule.ddim_steps(self.sample_steps).tolist()
        ab_all = self.schedule.alpha_bar
        for k in range(len(steps) - 1, -1, -1):
            t = steps[k]
            ab = float(ab_all[t])
            ab_prev = float(ab_all[steps[k - 1]]) if k > 0 else 1.0
            tt = torch.full((n,), t, dtype=torch.int64, device=device)
            with torch.no_grad():
                eps = self.denoiser(x, tt)
            x0 = ((x - math.sqrt(1 - ab) * eps) / math.sqrt(ab)).clamp(-1, 1)
            eps = (x - math.sqrt(ab) * x0) / math.sqrt(1 - ab)
            if guidance is not None:
                eps = eps - math.sqrt(1 - ab) * weight * guidance(x, tt).detach()
            # re-derived on both paths, so that weight 0 reproduces the unguided samples bit for bit
            x0 = (x - math.sqrt(1 - ab) * eps) / math.sqrt(ab)
            x = math.sqrt(ab_prev) * x0 + math.sqrt(1 - ab_prev) * eps
        return x
