"""ADD's environment critic, its CVaR regret, and the regret-guided level sampler.

* :class:`ReturnCritic`: a time-conditioned conv net that maps a (noisy) level tensor to logits
  over ``num_bins`` return bins (100 over ``[0, 1)`` in the official maze config).
* :class:`PathCritic`: the same map through a learned soft breadth-first search from the goal,
  so the path length from the agent, which a few convolutions cannot see, is one of its features.
* :class:`VectorCritic`: a time-conditioned MLP over a flat level vector (BipedalWalker's 8
  terrain parameters; the official code's critic there is such an MLP, 128 wide).
* :data:`CRITICS` and :func:`make_critic`: the critics by name (``add.critic``).
* :func:`two_hot_returns`: a level's episodic returns as the soft categorical target.
* :func:`cvar_regret`: the official ``cvar-mean`` metric, the mean of the best ``alpha`` of the
  return distribution minus its mean, differentiable in the probabilities.
* :class:`CriticTrainer`: the ring buffer of (level, target) rows and the cross-entropy
  updates on noised levels (no update until the buffer holds ``min_rows``).
* :class:`RegretGuidance` and :func:`sample_levels`: the gradient of the summed regret at the
  noisy sample, fed to :meth:`LevelDiffusion.sample`, then decoding by the domain's codec
  (:mod:`~traced_rl.curriculum.add_codecs`: repair, never reject).

Facts and their sources: docs/curriculum.md, "ADD".
"""

from __future__ import annotations

import torch
from torch import nn

from traced_rl.curriculum.add_codecs import LevelCodec, MazeCodec
from traced_rl.curriculum.diffusion import LevelDiffusion, timestep_embedding
from traced_rl.curriculum.level_codec import CHANNEL_AGENT as _AGENT
from traced_rl.curriculum.level_codec import CHANNEL_GOAL as _GOAL
from traced_rl.curriculum.level_codec import CHANNEL_WALL as _WALL

__all__ = [
    "ReturnCritic",
    "PathCritic",
    "VectorCritic",
    "discounted_walks",
    "CRITICS",
    "make_critic",
    "bins_mean",
    "spearman",
    "two_hot_returns",
    "cvar_regret",
    "CriticTrainer",
    "RegretGuidance",
    "sample_levels",
]


class ReturnCritic(nn.Module):
    """Logits ``float[B, num_bins]`` of the student's return on a noisy level ``x_t`` at step ``t``.

    Two 3x3 convs (SiLU, time embedding added after the first), mean pooling, a linear head:
    a small stand-in for the official encoder UNet.
    """

    def __init__(self, channels: int, num_bins: int = 100, hidden: int = 64, time_dim: int = 64):
        super().__init__()
        self.num_bins = num_bins
        self.time_dim = time_dim
        self.time_mlp = nn.Sequential(nn.Linear(time_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden))
        self.conv1 = nn.Conv2d(channels, hidden, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden, hidden, 3, padding=1)
        self.head = nn.Linear(hidden, num_bins)
        self.act = nn.SiLU()

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``x``: ``float[B, C, h, w]``, ``t``: ``int64[B]`` -> logits ``float[B, num_bins]``."""
        h = self.act(self.conv1(x) + self.time_mlp(timestep_embedding(t, self.time_dim))[:, :, None, None])
        h = self.act(self.conv2(h))
        return self.head(h.mean((-2, -1)))


def discounted_walks(free: torch.Tensor, goal: torch.Tensor, agent: torch.Tensor, gammas: torch.Tensor,
                     iterations: int) -> torch.Tensor:
    """The soft search of :class:`PathCritic`: ``float[B, G]``, the agent's value after ``iterations`` steps of::

        v <- goal + (gamma / 4) * free * (sum of v over the 4 neighbours),   from v = goal

    per discount, read as ``sum(agent * v)``. With 0/1 ``free`` (outside the grid: walls),
    one-hot ``goal`` and ``agent`` it is ``sum_{k <= iterations} (gamma / 4) ** k * W_k``,
    ``W_k`` the walks of ``k`` moves from the goal to the agent through free cells: 0 when the
    goal is out of reach (or over ``iterations`` moves away), led by ``(gamma / 4) ** d`` at
    the shortest path ``d``, so ``log`` of it is nearly linear in ``d``. A sum, not the max of
    an exact breadth-first search, because its backward pass is ~10x cheaper on the CPU
    (guidance differentiates it 50 times per batch).

    Args:
        free, goal, agent: ``float[B, 1, h, w]`` (free-space probability, goal and agent weights).
        gammas: ``float[G]`` discounts in ``(0, 1]``.
    """
    step = free * (gammas.view(1, -1, 1, 1) / 4)  # [B, G, h, w]
    v = goal.expand_as(step)
    for _ in range(iterations):
        p = nn.functional.pad(v, (1, 1, 1, 1))
        v = goal + step * (p[..., :-2, 1:-1] + p[..., 2:, 1:-1] + p[..., 1:-1, :-2] + p[..., 1:-1, 2:])
    return (agent * v).sum((-2, -1))


class PathCritic(nn.Module):
    """Logits ``float[B, num_bins]`` of the student's return on a noisy level ``x_t`` at step ``t``,
    read from a learned soft search from the goal.

    A maze's difficulty is mostly its path from the agent to the goal, which a few 3x3 convs and
    a mean pool cannot measure (:class:`ReturnCritic` learned only the marginal return
    distribution, docs/curriculum.md, ADD). Here each cell's free-space probability, goal weight
    and agent weight (softmaxes over the cells) are the level's wall, goal and agent channels
    (:mod:`~traced_rl.curriculum.level_codec`'s layout) times a learned scale, plus a learned
    correction from two 3x3 convs (time embedding added), zero at the start.
    :func:`discounted_walks` spreads value from the goal through free cells for each discount in
    ``gammas``; the head maps ``log`` of the agent's values (times a learned gate of ``t``), the
    pooled conv features and the time embedding to logits. Differentiable in ``x``, as guidance
    needs.
    """

    def __init__(self, channels: int, num_bins: int = 100, hidden: int = 32, time_dim: int = 64,
                 iterations: int = 32, gammas: tuple[float, ...] = (0.5, 1.0),
                 map_scale: tuple[float, float, float] = (5.0, 40.0, 40.0)):
        super().__init__()
        if iterations < 1 or not gammas or not all(0 < g <= 1 for g in gammas):
            raise ValueError(f"need iterations >= 1 and gammas in (0, 1], got {iterations}, {gammas}")
        if len(map_scale) != 3 or min(map_scale) <= 0:
            raise ValueError(f"map_scale must be 3 positive scales (free, goal, agent), got {map_scale}")
        self.num_bins, self.time_dim, self.iterations = num_bins, time_dim, iterations
        self.register_buffer("gammas", torch.tensor(gammas), persistent=False)
        self.time_mlp = nn.Sequential(nn.Linear(time_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden))
        self.conv1 = nn.Conv2d(channels, hidden, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden, hidden, 3, padding=1)
        # free-space, goal and agent logits: the level's own channels (scaled) plus a learned
        # correction, zero at the start, so the search is the exact one on clean levels from
        # the first step and learning starts from a meaningful path value. The goal and agent
        # scales start high: the generator's raw samples mark them faintly (on a run's ring the
        # agent channel peaks at ~0, not +1, over a floor of ~-1), and at 5 a softmax over the
        # cells put only ~half its weight on the marked cell (docs/curriculum.md, ADD)
        self.maps = nn.Conv2d(hidden, 3, 1)
        nn.init.zeros_(self.maps.weight)
        nn.init.zeros_(self.maps.bias)
        self.map_scale = nn.Parameter(torch.tensor(map_scale, dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("map_sign", torch.tensor([-1.0, 1.0, 1.0]).view(1, 3, 1, 1), persistent=False)
        self.head = nn.Sequential(nn.Linear(len(gammas) + 2 * hidden, hidden), nn.SiLU(), nn.Linear(hidden, num_bins))
        # how far to trust the search at step t: most of training is at steps where x_t is
        # nearly pure noise and the search meaningless; a gate of t learns that directly
        self.gate = nn.Linear(hidden, len(gammas))
        self.act = nn.SiLU()

    def path_values(self, x: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(values float[B, G], pooled float[B, hidden], temb float[B, hidden])``: the search's
        value at the agent per discount, the pooled conv features and the time embedding."""
        temb = self.time_mlp(timestep_embedding(t, self.time_dim))
        h = self.act(self.conv1(x) + temb[:, :, None, None])
        h = self.act(self.conv2(h))
        own = x[:, [_WALL, _GOAL, _AGENT]] * self.map_sign  # [B, 3, h, w]: free, goal, agent as +1
        m = self.maps(h) + self.map_scale * own
        free = torch.sigmoid(m[:, :1])  # [B, 1, h, w]
        goal = torch.softmax(m[:, 1].flatten(1), -1).view_as(free)
        agent = torch.softmax(m[:, 2].flatten(1), -1).view_as(free)
        values = discounted_walks(free, goal, agent, self.gammas, self.iterations)
        return values, h.mean((-2, -1)), temb

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``x``: ``float[B, C, h, w]``, ``t``: ``int64[B]`` -> logits ``float[B, num_bins]``."""
        values, pooled, temb = self.path_values(x, t)
        # 1e-30 < (0.5 / 4) ** 32: every path the search reaches stays apart in the log; / 32
        # brings a corridor's log value (~ -1.4 per move) near the features' scale
        path = torch.log(values + 1e-30) / 32 * torch.sigmoid(self.gate(temb))
        return self.head(torch.cat([path, pooled, temb], -1))


class VectorCritic(nn.Module):
    """Logits ``float[B, num_bins]`` of the student's return on a noisy level vector ``x_t`` at step ``t``.

    ``depth`` SiLU layers of ``hidden`` units over the flattened level, each adding its own
    projection of the time embedding, then a linear head: the shape of the official
    BipedalWalker critic (4 layers of 128).
    """

    def __init__(self, dim: int, num_bins: int = 100, hidden: int = 128, depth: int = 4, time_dim: int = 64):
        super().__init__()
        if dim < 1 or depth < 1:
            raise ValueError(f"need dim >= 1 and depth >= 1, got dim {dim}, depth {depth}")
        self.num_bins, self.time_dim = num_bins, time_dim
        self.time_mlp = nn.Sequential(nn.Linear(time_dim, hidden), nn.SiLU())
        self.layers = nn.ModuleList(nn.Linear(dim if i == 0 else hidden, hidden) for i in range(depth))
        self.time_proj = nn.ModuleList(nn.Linear(hidden, hidden) for _ in range(depth))
        self.head = nn.Linear(hidden, num_bins)
        self.act = nn.SiLU()

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``x``: ``float[B, *shape]`` (flattened), ``t``: ``int64[B]`` -> logits ``float[B, num_bins]``."""
        temb = self.time_mlp(timestep_embedding(t, self.time_dim))
        h = x.flatten(1)
        for layer, proj in zip(self.layers, self.time_proj, strict=True):
            h = self.act(layer(h) + proj(temb))
        return self.head(h)


CRITICS: dict[str, type[nn.Module]] = {"conv": ReturnCritic, "path": PathCritic, "mlp": VectorCritic}
#: the critics that read ``[C, h, w]`` maze images (the rest take any shape, flattened)
IMAGE_CRITICS = ("conv", "path")


def make_critic(name: str, shape: int | tuple[int, ...], num_bins: int) -> nn.Module:
    """The critic ``name`` (a key of :data:`CRITICS`) for level tensors of ``shape`` (one
    sample's; an ``int`` is a channel count) and ``num_bins`` bins."""
    if name not in CRITICS:
        raise ValueError(f"add.critic: unknown critic {name!r}; known: {sorted(CRITICS)}")
    channels_only = isinstance(shape, int)
    shape = (shape,) if channels_only else tuple(shape)
    if name in IMAGE_CRITICS:
        if not channels_only and len(shape) != 3:
            raise ValueError(f"add.critic={name} reads [C, h, w] maze images; this domain's levels are "
                             f"{list(shape)} vectors: use add.critic=mlp")
        return CRITICS[name](shape[0], num_bins=num_bins)
    dim = 1
    for n in shape:
        dim *= n
    return VectorCritic(dim, num_bins=num_bins)


def two_hot_returns(
    returns: torch.Tensor, mask: torch.Tensor, num_bins: int, low: float = 0.0, high: float = 1.0
) -> torch.Tensor:
    """Each level's episodic returns as one categorical target over ``num_bins`` bins.

    A return ``r`` (clipped to ``[low, high)``) in bin ``i = floor((r - low) / width)`` puts
    ``1 - f`` on bin ``i`` and ``f`` on bin ``min(i + 1, N - 1)``, ``f`` its fraction inside
    the bin; each of a level's ``E`` episodes weighs ``1 / E``.

    Args:
        returns: ``float[B, E]`` episodic returns, padded.
        mask: ``bool[B, E]``, True for real episodes; each row needs at least one.

    Returns:
        ``float32[B, num_bins]``, rows summing to 1.
    """
    if returns.shape != mask.shape or returns.dim() != 2:
        raise ValueError(f"returns and mask must both be [B, E], got {tuple(returns.shape)}, {tuple(mask.shape)}")
    count = mask.sum(-1)
    if (count == 0).any():
        raise ValueError(f"mask: levels {(count == 0).nonzero().flatten().tolist()} have no episode")
    width = (high - low) / num_bins
    r = returns.double().clamp(low, high - 1e-8)
    idx = ((r - low) / width).floor().long().clamp(0, num_bins - 1)
    frac = (r - low - idx * width) / width
    w = mask.double() / count.unsqueeze(-1)
    out = torch.zeros(returns.shape[0], num_bins, dtype=torch.float64)
    out.scatter_add_(1, idx, w * (1 - frac))
    out.scatter_add_(1, (idx + 1).clamp(max=num_bins - 1), w * frac)
    return out.float()


def cvar_regret(probs: torch.Tensor, alpha: float, low: float = 0.0, high: float = 1.0) -> torch.Tensor:
    """CVaR-minus-mean regret of categorical return distributions (official ``cvar-mean``).

    With ``N`` bins of width ``d`` and lower edges ``r_i``, returns uniform inside a bin, ``c``
    the cumulative probabilities and ``x_i = clip(c_i - (1 - alpha), 0, p_i)`` the mass of bin
    ``i`` in the upper ``alpha`` tail::

        regret = (1 / alpha) sum_i x_i (r_i + d (1 - x_i / (2 p_i))) - sum_i p_i (r_i + d / 2)

    i.e. the mean of the best ``alpha`` fraction of returns minus the mean return.

    Args:
        probs: ``float[B, N]``, rows summing to 1.
        alpha: tail fraction in ``(0, 1]`` (0.15 in the official maze config).

    Returns:
        ``float[B]``, differentiable in ``probs``.
    """
    if not 0 < alpha <= 1:
        raise ValueError(f"alpha must be in (0, 1], got {alpha}")
    n = probs.shape[-1]
    d = (high - low) / n
    edges = low + d * torch.arange(n, dtype=probs.dtype, device=probs.device)
    tail = (probs.cumsum(-1) - (1 - alpha)).clamp(min=0)
    tail = torch.minimum(tail, probs)
    # 1e-8 as in the official code: empty bins have tail 0, so the term vanishes there
    tail_mean = (tail * (edges + d * (1 - tail / (2 * probs + 1e-8)))).sum(-1) / alpha
    return tail_mean - (probs * (edges + d / 2)).sum(-1)


def bins_mean(probs: torch.Tensor, low: float = 0.0, high: float = 1.0) -> torch.Tensor:
    """Mean ``float[B]`` of categorical distributions ``float[B, N]`` over ``[low, high)`` (bin centres)."""
    n = probs.shape[-1]
    return (probs * (low + (high - low) * (torch.arange(n, dtype=probs.dtype) + 0.5) / n)).sum(-1)


def spearman(a: torch.Tensor, b: torch.Tensor) -> float:
    """Spearman's rank correlation of two ``float[N]`` samples (ties share their mean rank; 0 if one is constant)."""
    def ranks(x: torch.Tensor) -> torch.Tensor:
        _, inv, counts = torch.unique(x.double(), return_inverse=True, return_counts=True)
        first = torch.cumsum(counts, 0) - counts  # the rank of each distinct value's first copy
        return (first + (counts - 1) / 2)[inv]
    ra, rb = ranks(a), ranks(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    den = float(ra.norm() * rb.norm())
    return float((ra * rb).sum()) / den if den > 0 else 0.0


class CriticTrainer:
    """The critic's buffer of recent levels and targets, and its updates.

    Args:
        critic: maps ``(x_t, t)`` to logits ``[B, num_bins]``.
        diffusion: its schedule noises the buffer's levels (the critic guides at noisy steps).
        capacity: ring buffer rows (1600 official).
        batch_size: rows per update step, drawn without replacement (128 official).
        iterations: update steps per :meth:`update` (5 official).
        min_rows: no update below this many rows (official: the full buffer).
        lr, weight_decay: AdamW's (3e-4 and 0.05 official).
    """

    def __init__(
        self,
        critic: nn.Module,
        diffusion: LevelDiffusion,
        capacity: int = 1600,
        batch_size: int = 128,
        iterations: int = 5,
        min_rows: int | None = None,
        lr: float = 3e-4,
        weight_decay: float = 0.05,
    ):
        if batch_size > capacity:
            raise ValueError(f"batch_size ({batch_size}) must be <= capacity ({capacity})")
        self.critic = critic
        self.diffusion = diffusion
        self.capacity = capacity
        self.batch_size = batch_size
        self.iterations = iterations
        self.min_rows = capacity if min_rows is None else min_rows
        if not batch_size <= self.min_rows <= capacity:
            raise ValueError(f"min_rows must be in [{batch_size}, {capacity}], got {self.min_rows}")
        self.optimizer = torch.optim.AdamW(critic.parameters(), lr=lr, weight_decay=weight_decay)
        self.levels: torch.Tensor | None = None  # float[capacity, C, h, w]
        self.targets: torch.Tensor | None = None  # float[capacity, num_bins]
        self.rows = 0
        self.next = 0

    def add(self, x0: torch.Tensor, targets: torch.Tensor) -> None:
        """Append ``x0`` (``float[B, C, h, w]``, clean level tensors) and ``targets`` (``float[B, N]``)."""
        if x0.shape[0] != targets.shape[0]:
            raise ValueError(f"x0 has {x0.shape[0]} rows, targets {targets.shape[0]}")
        if self.levels is None:
            self.levels = torch.zeros(self.capacity, *x0.shape[1:])
            self.targets = torch.zeros(self.capacity, targets.shape[1])
        idx = (self.next + torch.arange(x0.shape[0])) % self.capacity
        self.levels[idx] = x0.detach().float().cpu()
        self.targets[idx] = targets.detach().float().cpu()
        self.next = int((self.next + x0.shape[0]) % self.capacity)
        self.rows = min(self.capacity, self.rows + x0.shape[0])

    def loss(self, x0: torch.Tensor, targets: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Cross-entropy of the critic on ``q_sample(x0, t)`` at uniform ``t`` against soft ``targets`` (a scalar)."""
        b = x0.shape[0]
        sched = self.diffusion.schedule
        t = torch.randint(0, sched.steps, (b,), generator=generator)
        x_t = sched.q_sample(x0, t, torch.randn(x0.shape, generator=generator))
        logp = torch.log_softmax(self.critic(x_t, t), -1)
        return -(targets * logp).sum(-1).mean()

    def update(self, generator: torch.Generator | None = None) -> float | None:
        """``iterations`` AdamW steps; the last loss, or ``None`` while the buffer is below ``min_rows``."""
        if self.rows < self.min_rows:
            return None
        last = None
        for _ in range(self.iterations):
            idx = torch.randperm(self.rows, generator=generator)[: self.batch_size]
            loss = self.loss(self.levels[idx], self.targets[idx], generator)
            self.optimizer.zero_grad()
            loss.backward()
            self.optimizer.step()
            last = float(loss.detach())
        return last


class RegretGuidance:
    """``grad_{x_t} sum_b cvar_regret(softmax(critic(x_t, t)))_b``, the guidance of :meth:`LevelDiffusion.sample`.

    The guidance weight is the sampler's ``weight`` argument (5.0 official for the maze).
    """

    def __init__(self, critic: nn.Module, alpha: float = 0.15, low: float = 0.0, high: float = 1.0):
        self.critic, self.alpha, self.low, self.high = critic, alpha, low, high

    def regret(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``float[B]`` regret estimates at ``x`` (``float[B, C, h, w]``), step ``t`` (``int64[B]``)."""
        return cvar_regret(torch.softmax(self.critic(x, t), -1), self.alpha, self.low, self.high)

    def __call__(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        with torch.enable_grad():
            x_in = x.detach().requires_grad_(True)
            return torch.autograd.grad(self.regret(x_in, t).sum(), x_in)[0]


def sample_levels(
    diffusion: LevelDiffusion,
    n: int,
    generator: torch.Generator | None = None,
    guidance: RegretGuidance | None = None,
    weight: float = 0.0,
    max_walls: int | None = None,
    codec: LevelCodec | None = None,
):
    """``n`` fresh levels from the (guided) diffusion model.

    Args:
        codec: decodes the samples (:mod:`~traced_rl.curriculum.add_codecs`); ``None``: the
            maze's, with ``max_walls``. Whatever it draws (BipedalWalker's terrain seeds) comes
            from ``generator`` after the sampling noise.

    Returns:
        ``(levels, repaired, x0)``: ``n`` levels (always valid: decoding repairs, see
        :func:`~traced_rl.curriculum.level_codec.decode_levels`), ``bool[n]`` the repaired
        ones, and the raw samples ``float[n, *shape]`` (what the official critic's buffer stores).
    """
    if codec is None:
        codec = MazeCodec(diffusion.shape[-1] + 2, max_walls)
    x0 = diffusion.sample(n, generator=generator, guidance=guidance, weight=weight)
    levels, repaired = codec.decode(x0, generator)
    return levels, repaired, x0
