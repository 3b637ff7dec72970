"""ADD as a :class:`~traced_rl.curriculum.learnability.Teacher`: the pre-trained generator, its
file, its pre-training, and the teacher that guides it by the critic's regret.

* :func:`pretrain_generator`: the diffusion model fitted to DR levels (the official code
  pre-trains on 10 M random mazes, or on uniform BipedalWalker parameters; we fit a small model
  on the CPU, see docs/curriculum.md).
* :func:`save_generator` / :func:`load_generator`: one ``.pt`` file with the model's domain,
  shape, sizes and weights; loading refuses a file of another domain, maze size or format,
  naming the file and what was expected.
* :class:`ADDTeacher`: every batch freshly sampled from the generator, guided by
  ``guidance_weight`` x the gradient of the critic's CVaR regret; after the student's update,
  the batch's episodic returns (two-hot over ``num_bins``) train the critic on the raw
  samples, as the official loop does (docs/curriculum.md, "ADD").

    python -m traced_rl.curriculum.add_teacher pretrain --out recipes/generators/maze15.pt --steps 6000
    python -m traced_rl.curriculum.add_teacher pretrain --domain bipedal --out recipes/generators/bipedal.pt
    python -m traced_rl.curriculum.add_teacher inspect recipes/generators/maze15.pt --samples 1000
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import time
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from traced_rl.curriculum.add import (
    CRITICS,
    CriticTrainer,
    RegretGuidance,
    bins_mean,
    sample_levels,
    spearman,
    two_hot_returns,
)
from traced_rl.curriculum.add_codecs import (
    BipedalCodec,
    LevelCodec,
    MazeCodec,
    generator_shape,
    make_codec,
)
from traced_rl.curriculum.diffusion import Denoiser, LevelDiffusion, NoiseSchedule, VectorDenoiser
from traced_rl.curriculum.level_codec import NUM_CHANNELS as CHANNELS
from traced_rl.envs.bipedal.generators import FullGenerator
from traced_rl.envs.bipedal.level import BAND_NAMES, PARAM_NAMES
from traced_rl.envs.maze.generators import ClutterGenerator
from traced_rl.scoring.episodes import find_episodes

__all__ = ["GENERATOR_FORMAT", "pretrain_generator", "save_generator", "load_generator", "file_digest",
           "ADDTeacher", "level_statistics", "bipedal_statistics", "mean_p10_p90", "distinct_levels", "total_variation"]

GENERATOR_FORMAT = "traced_rl/add-generator/1"


# ---------------------------------------------------------------------------- the generator file
def _denoiser_sizes(d: torch.nn.Module) -> dict[str, Any]:
    """What rebuilds ``d`` (:func:`_build_denoiser`'s arguments)."""
    if isinstance(d, Denoiser):
        return {"kind": "conv", "hidden": d.inp.out_channels, "depth": len(d.body) + 2, "time_dim": d.time_dim,
                "global_context": d.global_context}
    if isinstance(d, VectorDenoiser):
        return {"kind": "mlp", "hidden": d.hidden, "depth": len(d.layers) + 1, "time_dim": d.time_dim}
    raise TypeError(f"save_generator stores a Denoiser or a VectorDenoiser, got {type(d).__name__}")


def _build_denoiser(shape: list[int], sizes: dict[str, Any]) -> torch.nn.Module:
    sizes = dict(sizes)
    # files written before the vector denoiser have no kind (conv), nor, before the global
    # context existed, that key (their denoiser had none)
    if sizes.pop("kind", "conv") == "mlp":
        return VectorDenoiser(shape[0], **sizes)
    return Denoiser(shape[0], **{"global_context": False, **sizes})


def save_generator(path: str | Path, diffusion: LevelDiffusion, *, domain: str, size: int | None = None,
                   info: dict[str, Any] | None = None) -> Path:
    """Write ``diffusion`` (its denoiser's sizes and weights) for levels of ``domain`` (and
    maze ``size``, the outer size, border included) to ``path``."""
    sizes = _denoiser_sizes(diffusion.denoiser)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    obj = {"format": GENERATOR_FORMAT, "domain": domain, "size": None if size is None else int(size),
           "shape": list(diffusion.shape), "denoiser": sizes,
           "schedule_steps": diffusion.schedule.steps, "sample_steps": diffusion.sample_steps,
           "state": diffusion.denoiser.state_dict(), "info": dict(info or {})}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    tmp.replace(path)
    return path


def file_digest(path: str | Path) -> str:
    """SHA-256 of a file (a run's checkpoint records its generator's)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _read_generator(path: Path, size_hint: int | None = 15, domain: str = "maze") -> dict[str, Any]:
    """The stored dict of a generator file; refuses a missing, unreadable or foreign file by name."""
    if not path.is_file():
        how = f"--size {size_hint}" if domain == "maze" else f"--domain {domain}"
        raise FileNotFoundError(f"ADD generator {path}: no such file (make one with `python -m "
                                f"traced_rl.curriculum.add_teacher pretrain {how} --out {path}`)")
    try:
        obj = torch.load(path, weights_only=False, map_location="cpu")
    except Exception as err:  # torch raises unpickling, zip and EOF errors of many types
        raise ValueError(f"ADD generator {path} is truncated or not a torch file ({type(err).__name__}: {err})") from err
    if not isinstance(obj, dict) or obj.get("format") != GENERATOR_FORMAT:
        got = obj.get("format") if isinstance(obj, dict) else type(obj).__name__
        raise ValueError(f"ADD generator {path}: format {got!r}, expected {GENERATOR_FORMAT!r} (a file written by "
                         f"save_generator)")
    return obj


def _describe(domain: str, size: int | None, shape: list[int]) -> str:
    return f"domain {domain!r}" + (f", size {size}" if size is not None else "") + f" (samples {shape})"


def load_generator(path: str | Path, *, domain: str, size: int | None = None,
                   sample_steps: int | None = None) -> LevelDiffusion:
    """The :class:`LevelDiffusion` stored at ``path`` for ``domain`` (and maze ``size``);
    refuses a missing or unreadable file, or one of another format, domain, maze size or
    sample shape, naming the file and what was expected."""
    path = Path(path)
    obj = _read_generator(path, size, domain)
    size = None if size is None or domain != "maze" else int(size)  # only a maze has a size
    expected = (domain, size, list(generator_shape(domain, size)))
    got = (obj["domain"], obj["size"], list(obj["shape"]))
    if got != expected:
        raise ValueError(f"ADD generator {path} is for {_describe(*got)}; this run needs {_describe(*expected)}")
    den = _build_denoiser(list(obj["shape"]), obj["denoiser"])
    den.load_state_dict(obj["state"])
    den.requires_grad_(False)
    return LevelDiffusion(tuple(obj["shape"]), NoiseSchedule(obj["schedule_steps"]), den,
                          sample_steps=sample_steps or obj["sample_steps"])


# ---------------------------------------------------------------------------- pre-training
def pretrain_generator(size: int = 15, *, max_walls: int = 60, steps: int = 6000, batch_size: int = 128,
                       lr: float = 1e-3, hidden: int = 64, depth: int = 4, seed: int = 0,
                       progress=None, domain: str = "maze") -> tuple[LevelDiffusion, dict[str, Any]]:
    """A :class:`LevelDiffusion` fitted to DR levels, a fresh batch every step, AdamW with a
    cosine-decayed ``lr``: for the maze ``ClutterGenerator(size, max_walls)`` through a conv
    :class:`Denoiser`; for BipedalWalker ``FullGenerator`` (each parameter uniform over its
    FULL range, as the official generator's data) through a :class:`VectorDenoiser`
    (``size`` and ``max_walls`` unused).

    Returns the model and what was done (steps, seconds, the last losses);
    ``progress(step, steps, loss)`` is called every 100 steps.
    """
    torch.manual_seed(seed)
    codec = make_codec(domain, size)
    if domain == "maze":
        gen = ClutterGenerator(size, max_walls=max_walls, seed=seed + 1)
        denoiser = Denoiser(CHANNELS, hidden=hidden, depth=depth)
    else:
        gen = FullGenerator(seed=seed + 1)
        denoiser = VectorDenoiser(codec.shape[0], hidden=hidden, depth=depth)
    # the official samplers' respacing: ddim50 for the maze, ddim200 for BipedalWalker
    diffusion = LevelDiffusion(codec.shape, denoiser=denoiser, sample_steps=50 if domain == "maze" else 200)
    opt = torch.optim.AdamW(diffusion.parameters(), lr=lr, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    g = torch.Generator().manual_seed(seed + 2)
    losses: list[float] = []
    start = time.perf_counter()
    for step in range(1, steps + 1):
        loss = diffusion.loss(codec.encode(gen.sample(batch_size)), generator=g)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if progress is not None and (step % 100 == 0 or step == steps):
            progress(step, steps, sum(losses[-100:]) / len(losses[-100:]))
    info = {"domain": domain, "steps": steps, "batch_size": batch_size, "lr": lr, "seed": seed,
            **({"max_walls": max_walls} if domain == "maze" else {}),
            "seconds": time.perf_counter() - start, "final_loss": sum(losses[-100:]) / len(losses[-100:]),
            "threads": torch.get_num_threads()}
    return diffusion, info


def level_statistics(levels) -> dict[str, torch.Tensor]:
    """Per level of a ``MazeLevel[B]``: ``walls`` (interior wall cells), ``solvable`` (the goal
    reachable) and ``path`` (BFS moves from agent to goal, -1 if unreachable)."""
    m = levels.metrics()
    return {"walls": m["num_blocks"], "solvable": m["solvable"],
            "path": torch.where(m["solvable"], m["shortest_path_length"], -1)}


def mean_p10_p90(x: torch.Tensor) -> str:
    """``"mean (p10-p90)"`` of a ``float[N]`` sample, as the level tables print it; ``-`` if empty."""
    return f"{x.mean():.1f} ({x.quantile(0.1):.0f}-{x.quantile(0.9):.0f})" if x.numel() else "-"


def distinct_levels(levels) -> int:
    """How many different levels a ``MazeLevel[B]`` holds (walls, agent, its direction, goal)."""
    key = torch.cat([levels.walls.flatten(1).long(), levels.agent_pos, levels.agent_dir[:, None], levels.goal_pos], 1)
    return int(torch.unique(key, dim=0).shape[0])


def total_variation(a: torch.Tensor, b: torch.Tensor) -> float:
    """Total-variation distance between the empirical distributions of two ``int64[N]`` samples
    (0: the same histogram, 1: disjoint supports)."""
    n = int(max(a.max(), b.max())) + 1 if a.numel() and b.numel() else 1
    pa = torch.bincount(a, minlength=n).double() / max(a.numel(), 1)
    pb = torch.bincount(b, minlength=n).double() / max(b.numel(), 1)
    return float((pa - pb).abs().sum() / 2)


#: what ``ADDTeacher``'s critic ring may store for a played level (``add.critic_rows``)
CRITIC_ROWS = ("decoded", "raw")


# ---------------------------------------------------------------------------- the teacher
class ADDTeacher:
    """ADD's levels: a fresh regret-guided sample for every batch, no level buffer.

    Args:
        diffusion: the pre-trained generator (:func:`load_generator`); frozen.
        critic: the environment critic (one of :data:`~traced_rl.curriculum.add.CRITICS`).
        guidance_weight: ω (5.0 official for the maze, 25.0 for BipedalWalker); 0 samples the
            pre-trained distribution.
        alpha: the CVaR tail of the regret (0.15 official).
        max_walls: the maze decoder's wall cap (the official code keeps ``n_clutter - 1`` = 59);
            only used without ``codec``.
        return_key: the reward summed into episodic returns.
        codec: the domain's levels to and from the generator's tensors
            (:mod:`~traced_rl.curriculum.add_codecs`); its ``return_range`` is what the critic's
            bins cover. ``None``: the maze's (returns in ``[0, 1]``).
        critic_capacity, critic_batch, critic_iterations, critic_lr, critic_weight_decay:
            :class:`~traced_rl.curriculum.add.CriticTrainer`'s (1600, 128, 5, 3e-4, 0.05 official).
        generator_digest: the generator file's SHA-256, kept in the state so that a resume
            with another file is refused.
        seed: the teacher's own generator (sampling noise, the critic's noise and draws).
        critic_rows: what the critic's ring stores for each played level: ``"decoded"``, the
            encoding of the level the env built (crisp +-1 marks), or ``"raw"``, the generator's
            raw sample, as the official code does (faint agent and goal marks, which the critic
            learned far worse from: docs/curriculum.md, ADD).
    """

    def __init__(self, diffusion: LevelDiffusion, critic: torch.nn.Module, *, guidance_weight: float = 5.0,
                 alpha: float = 0.15, max_walls: int | None = 59, return_key: NestedKey = ("next", "reward"),
                 critic_capacity: int = 1600, critic_batch: int = 128, critic_iterations: int = 5,
                 critic_lr: float = 3e-4, critic_weight_decay: float = 0.05, generator_digest: str | None = None,
                 seed: int = 0, critic_rows: str = "decoded", codec: LevelCodec | None = None):
        if guidance_weight < 0:
            raise ValueError(f"guidance_weight must be >= 0, got {guidance_weight}")
        if critic_rows not in CRITIC_ROWS:
            raise ValueError(f"critic_rows must be one of {CRITIC_ROWS}, got {critic_rows!r}")
        self.critic_rows = critic_rows
        self.codec = codec if codec is not None else MazeCodec(diffusion.shape[-1] + 2, max_walls)
        if tuple(self.codec.shape) != tuple(diffusion.shape):
            raise ValueError(f"the generator's samples are {list(diffusion.shape)}, the {self.codec.domain} codec's "
                             f"{list(self.codec.shape)}")
        self.diffusion, self.critic = diffusion, critic
        self.trainer = CriticTrainer(critic, diffusion, capacity=critic_capacity, batch_size=critic_batch,
                                     iterations=critic_iterations, lr=critic_lr, weight_decay=critic_weight_decay)
        # the regret over a [0, 1] return domain whatever the returns' range, as the official
        # tutor computes it: ω means the same for every domain's bins
        self.guidance = RegretGuidance(critic, alpha)
        self.guidance_weight, self.return_key = float(guidance_weight), return_key
        self.generator_digest = generator_digest
        self.rng = torch.Generator().manual_seed(int(seed))
        self._x0: torch.Tensor | None = None  # the proposed batch's critic rows (critic_rows)

    def propose(self, n: int, updates: int) -> tuple[Any, dict[str, float]]:
        # weight 0: no critic gradient to compute (the unguided sampler, bit for bit)
        guidance = self.guidance if self.guidance_weight else None
        levels, repaired, x0 = sample_levels(self.diffusion, n, generator=self.rng, guidance=guidance,
                                             weight=self.guidance_weight, codec=self.codec)
        self._x0 = self.codec.encode(levels).to(x0) if self.critic_rows == "decoded" else x0
        with torch.no_grad():
            regret = self.guidance.regret(x0, torch.zeros(n, dtype=torch.int64))
        return levels, {"teacher/add_repaired": float(repaired.float().mean()),
                        "teacher/add_predicted_regret": float(regret.mean())}

    def observe(self, levels, batch: TensorDictBase, updates: int) -> dict[str, float]:
        """Train the critic on the batch's episodic returns (row ``i`` played ``levels[i]``);
        a level without a complete episode has no target and is left out."""
        if self._x0 is None or self._x0.shape[0] != batch.shape[0]:
            raise RuntimeError("ADDTeacher.observe needs the batch of its last propose()")
        ep = find_episodes(batch)
        returns = ep.sum(batch[self.return_key].squeeze(-1))
        done = ep.complete
        rows, ret = ep.row[done], returns[done]
        n = batch.shape[0]
        count = torch.bincount(rows, minlength=n)
        width = max(int(count.max()) if rows.numel() else 0, 1)
        # each complete episode's place in its row: episodes are in segment order (row by row)
        slot = torch.arange(rows.numel()) - (torch.cumsum(count, 0) - count)[rows]
        padded = torch.zeros(n, width)
        mask = torch.zeros(n, width, dtype=torch.bool)
        padded[rows, slot], mask[rows, slot] = ret.float(), True
        have = count > 0
        metrics = {"teacher/add_levels_with_returns": float(have.sum())}
        if int(have.sum()) >= 3 and self.trainer.rows >= self.trainer.min_rows:
            # does the critic (trained, not yet on these levels) rank them as the student's returns do?
            with torch.no_grad():
                x0 = self._x0[have]
                probs = torch.softmax(self.critic(x0, torch.zeros(x0.shape[0], dtype=torch.int64)), -1)
            actual = (padded[have] * mask[have]).sum(-1) / mask[have].sum(-1)
            metrics["teacher/add_critic_spearman"] = spearman(bins_mean(probs, *self.codec.return_range), actual)
        if bool(have.any()):
            self.trainer.add(self._x0[have], two_hot_returns(padded[have], mask[have], self.critic.num_bins,
                                                             *self.codec.return_range))
        loss = self.trainer.update(self.rng)
        metrics["teacher/add_critic_rows"] = float(self.trainer.rows)
        if loss is not None:
            metrics["teacher/add_critic_loss"] = loss
        return metrics

    def state_dict(self) -> dict[str, Any]:
        t = self.trainer
        return {"critic": self.critic.state_dict(), "optimizer": t.optimizer.state_dict(),
                "levels": t.levels, "targets": t.targets, "rows": t.rows, "next": t.next,
                "rng": self.rng.get_state(), "x0": self._x0,
                "generator_digest": self.generator_digest, "critic_kind": _critic_kind(self.critic),
                "critic_rows": self.critic_rows}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        saved = state.get("generator_digest")
        if saved is not None and self.generator_digest is not None and saved != self.generator_digest:
            raise ValueError(f"this run was trained with an ADD generator of SHA-256 {saved[:12]}..., the file given "
                             f"now has {self.generator_digest[:12]}...: resume with the run's own generator file")
        # (state key, this start's value, what states from before the key had, the config key)
        for key, mine, before, option in (("critic_kind", _critic_kind(self.critic), "conv", "add.critic"),
                                          ("critic_rows", self.critic_rows, "raw", "add.critic_rows")):
            had = state.get(key, before)
            if had != mine:
                raise ValueError(f"this run has {option}={had}, this start {option}={mine}: "
                                 f"resume with {option}={had}")
        t = self.trainer
        self.critic.load_state_dict(state["critic"])
        t.optimizer.load_state_dict(state["optimizer"])
        t.levels, t.targets, t.rows, t.next = state["levels"], state["targets"], state["rows"], state["next"]
        self.rng.set_state(state["rng"])
        self._x0 = state["x0"]


def _critic_kind(critic: torch.nn.Module) -> str:
    """The ``add.critic`` name of a critic module (its class's key in :data:`CRITICS`)."""
    return next((k for k, cls in CRITICS.items() if type(critic) is cls), type(critic).__name__)


# ---------------------------------------------------------------------------- command line
#: ``pretrain``'s defaults per domain (the maze's made recipes/generators/maze15.pt, the
#: BipedalWalker's recipes/generators/bipedal.pt; docs/curriculum.md, ADD)
PRETRAIN_DEFAULTS = {"maze": {"steps": 6000, "batch": 128, "hidden": 64, "depth": 4},
                     "bipedal": {"steps": 4000, "batch": 512, "hidden": 128, "depth": 3}}


def _pretrain(args: argparse.Namespace) -> None:
    torch.set_num_threads(args.threads)
    for key, value in PRETRAIN_DEFAULTS[args.domain].items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    what = (f"maze size {args.size}, DR levels (max_walls {args.max_walls})" if args.domain == "maze"
            else "BipedalWalker, DR levels (each parameter uniform over its FULL range)")
    print(f"pre-training the ADD generator: {what}, {args.steps} steps x {args.batch} levels, denoiser "
          f"{args.hidden} {'channels' if args.domain == 'maze' else 'units'} x {args.depth} layers, "
          f"{args.threads} thread(s)", flush=True)

    def progress(step: int, steps: int, loss: float) -> None:
        print(f"step {step}/{steps}: loss {loss:.4f}", flush=True)

    diffusion, info = pretrain_generator(args.size, max_walls=args.max_walls, steps=args.steps,
                                         batch_size=args.batch, lr=args.lr, hidden=args.hidden, depth=args.depth,
                                         seed=args.seed, progress=progress, domain=args.domain)
    path = save_generator(args.out, diffusion, domain=args.domain, size=args.size if args.domain == "maze" else None,
                          info=info)
    print(f"wrote {path} ({path.stat().st_size / 1024:.0f} KiB) after {info['seconds'] / 60:.1f} min", flush=True)


def bipedal_statistics(levels) -> dict[str, torch.Tensor]:
    """Per level of a ``BipedalLevel[B]``: ``bins`` (``int64[B, 8]``, each parameter's tenth of
    its FULL range, ``stair_steps`` its value - 1) and ``band`` (``int64[B]``, the difficulty band)."""
    codec = BipedalCodec()
    u = (codec.encode(levels) + 1) / 2  # [B, 8] in [0, 1]
    bins = (u * 10).floor().long().clamp(0, 9)
    bins[:, -1] = levels.params[:, -1].round().long() - 1
    return {"bins": bins, "band": levels.difficulty_band().long()}


def _inspect_bipedal(args: argparse.Namespace, diffusion: LevelDiffusion, obj: dict[str, Any]) -> None:
    g = torch.Generator().manual_seed(args.seed)
    codec = BipedalCodec()
    start = time.perf_counter()
    levels, repaired, _ = sample_levels(diffusion, args.samples, generator=g, codec=codec)
    seconds = time.perf_counter() - start
    ref = FullGenerator(seed=args.seed).sample(args.samples)
    dr = FullGenerator(seed=args.seed + 1).sample(args.samples)  # its TV to ref: the sampling noise
    print(f"{args.file}: {obj['info']}")
    print(f"sampled {args.samples} levels in {seconds:.1f} s ({diffusion.sample_steps} DDIM steps, "
          f"{torch.get_num_threads()} thread(s)); repaired {repaired.float().mean():.3f}")
    s, d, r = bipedal_statistics(levels), bipedal_statistics(dr), bipedal_statistics(ref)
    print("| parameter | generator mean (p10-p90) | DR mean (p10-p90) | TV to DR (10 bins): generator | DR |")
    print("|---|---|---|---:|---:|")
    for i, name in enumerate(PARAM_NAMES):
        tv_g, tv_d = total_variation(s["bins"][:, i], r["bins"][:, i]), total_variation(d["bins"][:, i], r["bins"][:, i])
        print(f"| {name} | {_mean_p10_p90_2(levels.params[:, i])} | {_mean_p10_p90_2(dr.params[:, i])} | "
              f"{tv_g:.3f} | {tv_d:.3f} |")
    for name, st in (("generator", s), ("DR", d)):
        share = torch.bincount(st["band"], minlength=len(BAND_NAMES)).float() / args.samples
        print(f"{name} bands: " + ", ".join(f"{b} {v:.3f}" for b, v in zip(BAND_NAMES, share.tolist(), strict=True)))


def _mean_p10_p90_2(x: torch.Tensor) -> str:
    return f"{x.mean():.2f} ({x.quantile(0.1):.2f}-{x.quantile(0.9):.2f})"


def _inspect(args: argparse.Namespace) -> None:
    torch.set_num_threads(args.threads)
    obj = _read_generator(args.file)
    diffusion = load_generator(args.file, domain=obj["domain"], size=obj["size"], sample_steps=args.sample_steps)
    if obj["domain"] == "bipedal":
        return _inspect_bipedal(args, diffusion, obj)
    size = obj["size"]
    g = torch.Generator().manual_seed(args.seed)
    start = time.perf_counter()
    levels, repaired, _ = sample_levels(diffusion, args.samples, generator=g, max_walls=59)
    seconds = time.perf_counter() - start
    max_walls = obj["info"].get("max_walls", 60)
    ref = level_statistics(ClutterGenerator(size, max_walls=max_walls, seed=args.seed).sample(args.samples))
    # a second DR sample: its distance to the first is the sampling noise of the TV columns
    dr = ClutterGenerator(size, max_walls=max_walls, seed=args.seed + 1).sample(args.samples)
    print(f"{args.file}: {obj['info']}")
    print(f"sampled {args.samples} levels in {seconds:.1f} s ({diffusion.sample_steps} DDIM steps, "
          f"{torch.get_num_threads()} thread(s))")
    print(f"| levels ({args.samples}) | repaired | solvable | distinct | walls mean (p10-p90) | "
          "path mean, solvable (p10-p90) | TV to DR: walls | TV to DR: path |")
    # TV: total variation to another DR sample of the same size (path: unsolvable as its own value)
    print("|---|---:|---:|---:|---|---|---:|---:|")
    for name, lv, rep in (("generator", levels, repaired), ("DR", dr, None)):
        s = level_statistics(lv)
        w, p = s["walls"].float(), s["path"][s["solvable"]].float()
        tv_w, tv_p = total_variation(s["walls"], ref["walls"]), total_variation(s["path"] + 1, ref["path"] + 1)
        print(f"| {name} | {'-' if rep is None else f'{rep.float().mean():.3f}'} | "
              f"{s['solvable'].float().mean():.3f} | {distinct_levels(lv)} | {mean_p10_p90(w)} | {mean_p10_p90(p)} | {tv_w:.3f} | {tv_p:.3f} |")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m traced_rl.curriculum.add_teacher", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("pretrain", help="fit the generator to DR levels and write it")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--domain", choices=tuple(PRETRAIN_DEFAULTS), default="maze")
    p.add_argument("--size", type=int, default=15, help="the maze's outer size")
    p.add_argument("--max-walls", type=int, default=60, help="the maze DR generator's wall cap")
    # None: PRETRAIN_DEFAULTS of the domain
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--batch", type=int, default=None)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--hidden", type=int, default=None)
    p.add_argument("--depth", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    i = sub.add_parser("inspect", help="a generator's samples against DR's (maze: validity, walls and shortest "
                                       "paths; BipedalWalker: each parameter's distribution and the bands)")
    i.add_argument("file", type=Path)
    i.add_argument("--samples", type=int, default=1000)
    i.add_argument("--seed", type=int, default=0)
    i.add_argument("--sample-steps", type=int, default=None, help="DDIM steps (default: the file's)")
    i.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    try:
        (_pretrain if args.cmd == "pretrain" else _inspect)(args)
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from err


if __name__ == "__main__":
    main()
