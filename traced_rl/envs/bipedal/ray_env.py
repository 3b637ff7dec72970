"""`RayBipedalEnv`: :class:`BipedalLevelEnv` slices in Ray actors, one TorchRL env.

``W`` actors each hold a :class:`~traced_rl.envs.bipedal.env.BipedalLevelEnv` of ``E``
slots; the batch is ``[W, E]`` (as :class:`~traced_rl.envs.bipedal.parallel.ParallelBipedalEnv`,
so the recipe's loop needs no change) and slot ``(w, e)`` is flat slot ``w * E + e``.
The actors may live on other machines of a Ray cluster; the policy, the curriculum and the
learner stay in this process. Same contract as the serial env and ``ParallelBipedalEnv``:
same keys and specs; ``reset(levels=BipedalLevel[k], level_ids=int64[k])`` for the ``k``
slots being reset in flat (row-major) order (a ``[W, E]`` batch is fine too), validated here
before any actor changes; ids missing from a call are assigned here, unique across actors;
AutoReplay runs in the actors (a done slot restarts its own level); under a level source
(:func:`~traced_rl.envs.level_source.use_level_source`) the ended slots' levels are drawn
here and sent to their actors. Identical levels, seeds and actions give bit-identical
observations, rewards and dones to ``BipedalLevelEnv(W * E)`` (tested).

Why not TorchRL's ``RayCollector``: its remote collectors own the env *and* the policy and
reset their envs themselves, with no way to hand a reset the levels that the curriculum
picks per slot, in this process, at every rollout start and (``replay_draws=episode``) at
every episode end; so here only the walkers are remote and every step is one batched
``ray.get`` over all actors.

Every step is one round trip to every actor (about 1 ms on a loaded 2-core VM), so give each
actor several envs; it pays only with free cores (or other machines) for the actors.

    env = RayBipedalEnv(num_workers=2, envs_per_worker=4)   # starts a local Ray cluster if none
    td = env.reset(levels=EasyGenerator(seed=0).sample(8))  # td: [2, 4]
    rollout = env.rollout(2048, policy, break_when_any_done=False)  # [2, 4, 2048]
    env.close()                                             # kills the actors

Ray is imported when the first env is built, never by ``import traced_rl``
(``pip install -e ".[cluster]"`` installs it).
"""

from __future__ import annotations

import logging
import os
import time
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from traced_rl.envs.bipedal.env import (
    ACTION_DIM,
    OBS_DIM,
    BipedalLevelEnv,
    check_reset_levels,
    worker_slot_levels,
)
from traced_rl.envs.bipedal.level import BipedalLevel, level_spec
from traced_rl.envs.bipedal.walker import MAX_EPISODE_STEPS
from traced_rl.envs.level_source import LevelSource, draw_levels

__all__ = ["RayBipedalEnv", "import_ray"]

log = logging.getLogger("traced_rl")

#: the local Ray cluster an env started: whether it is up, and how many live envs use it
#: (the last one to close shuts it down)
_LOCAL_CLUSTER = {"up": False, "users": 0}


def import_ray():
    """``import ray``, or an ``ImportError`` saying how to install it."""
    try:
        import ray
    except ImportError as err:
        raise ImportError('RayBipedalEnv (env.backend=ray) needs Ray, which the default install leaves out: '
                          'pip install -e ".[cluster]"') from err
    return ray


class _Slice:
    """What one actor runs: a :class:`BipedalLevelEnv` of ``E`` slots; numpy in and out."""

    def __init__(self, num_envs: int, max_steps: int, resample_seeds: bool, seed: int | None,
                 first_level_id: int):
        torch.set_num_threads(1)  # Box2D is the work; torch only carries small tensors
        self.env = BipedalLevelEnv(num_envs, max_steps=max_steps, resample_seeds=resample_seeds, seed=seed,
                                   first_level_id=first_level_id)

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """Current ``observation`` ``float32[E, 24]`` and ``level_id`` ``int64[E]``."""
        # the env's last observation (its episodes started at construction; another start
        # would draw new seeds with resample_seeds)
        return self.env._s.obs.copy(), self.env.level_ids.numpy()

    def ping(self) -> None:
        return None

    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``action`` ``[E, 4]`` (any float dtype, taken as is) -> ``observation`` ``float32[E, 24]``,
        ``reward`` ``float32[E, 1]``, ``terminated`` / ``truncated`` ``bool[E, 1]``."""
        td = TensorDict._new_unsafe({"action": torch.tensor(action)}, batch_size=self.env.batch_size)
        out = self.env._step(td)
        return (out["observation"].numpy(), out["reward"].numpy(), out["terminated"].numpy(),
                out["truncated"].numpy())

    def reset(self, mask: np.ndarray | None, params: np.ndarray | None, seeds: np.ndarray | None,
              level_ids: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Reset the slots of ``mask`` (``bool[E]``; ``None``: all) with the levels ``params``
        ``float32[k, 8]``, ``seeds`` ``int64[k]``, ``level_ids`` ``int64[k]``, or without
        (``None``: a restart of their own levels); returns the new :meth:`state`."""
        td = None if mask is None else TensorDict._new_unsafe(
            {"_reset": torch.tensor(mask).unsqueeze(-1)}, batch_size=self.env.batch_size)
        levels = ids = None
        if params is not None:
            levels = BipedalLevel(params=torch.tensor(params), seed=torch.tensor(seeds), batch_size=[len(seeds)])
            ids = torch.tensor(level_ids)
        out = self.env._reset(td, levels=levels, level_ids=ids)
        return out["observation"].numpy(), out["level_id"].numpy()

    def levels(self) -> tuple[np.ndarray, np.ndarray]:
        """The loaded levels: ``params`` ``float32[E, 8]``, ``seed`` ``int64[E]``."""
        levels = self.env.levels
        return levels.params.numpy(), levels.seed.numpy()

    def set_seed(self, seed: int | None) -> tuple[np.ndarray, np.ndarray]:
        self.env._set_seed(seed)
        return self.state()


class _State:
    """This process's copy of what the actors report, kept off the ``nn.Module``."""

    def __init__(self, w: int, e: int):
        self.obs = np.zeros((w, e, OBS_DIM), dtype=np.float32)  # [W, E, 24], the actors' last observations
        self.level_ids = torch.zeros(w, e, dtype=torch.int64)  # [W, E]
        self.next_level_id = w * e


class RayBipedalEnv(EnvBase):
    """``num_workers`` Ray actors of ``envs_per_worker`` BipedalWalker slots, batch ``[W, E]``.

    Args:
        num_workers: actors ``W`` (1 CPU each).
        envs_per_worker: slots ``E`` per actor.
        max_steps / resample_seeds: as :class:`BipedalLevelEnv`.
        seed: actor ``w`` seeds its generator with ``seed + w`` (default levels, resampled seeds),
            as ``make_parallel_bipedal_env``.
        ray_address: ``None``: the Ray this process is connected to, else the cluster that
            ``RAY_ADDRESS`` names, else a new local one (``num_cpus = max(W, cpu_count)``, no
            dashboard, actor logs not forwarded; shut down when its last env closes);
            ``"auto"`` / ``"host:port"``: join that cluster (``ray.init(address=...)``; a process
            already connected keeps its connection).
        start_timeout: seconds to wait for the actors to start (a cluster without ``W`` free
            CPUs never places them) before ``RuntimeError``.

    The actors need ``traced_rl`` importable (an editable install on every node).
    """

    #: where auto-resets take the next level from (``None``: each actor replays its slots' levels)
    level_source: LevelSource | None = None

    def __init__(self, num_workers: int, envs_per_worker: int, *, max_steps: int = MAX_EPISODE_STEPS,
                 resample_seeds: bool = False, seed: int | None = None, ray_address: str | None = None,
                 start_timeout: float = 300.0):
        if num_workers < 1 or envs_per_worker < 1:
            raise ValueError(f"need num_workers >= 1 and envs_per_worker >= 1, got {num_workers}, {envs_per_worker}")
        ray = import_ray()
        super().__init__(batch_size=torch.Size([num_workers, envs_per_worker]), device="cpu")
        self.num_workers, self.envs_per_worker = num_workers, envs_per_worker
        self._make_specs()
        self._st = _State(num_workers, envs_per_worker)
        self._actors: list = []
        self._owns_cluster = _connect(ray, ray_address, num_workers)
        try:
            remote = ray.remote(num_cpus=1)(_Slice)
            self._actors = [remote.remote(envs_per_worker, max_steps, resample_seeds,
                                          None if seed is None else int(seed) + w, w * envs_per_worker)
                            for w in range(num_workers)]
            try:
                states = ray.get([a.state.remote() for a in self._actors], timeout=start_timeout)
            except ray.exceptions.GetTimeoutError:
                total = ray.cluster_resources().get("CPU", 0)
                raise RuntimeError(
                    f"{num_workers} Ray actors of 1 CPU each did not start within {start_timeout:.0f} s (the "
                    f"cluster has {total:g} CPUs; too few, or a machine too busy to start the actors' "
                    f"Python processes)") from None
        except BaseException:
            self._shutdown()
            raise
        self._take_states(range(num_workers), states)
        self.is_closed = False

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        shape = (self.num_workers, self.envs_per_worker)
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*shape, OBS_DIM), dtype=torch.float32),
            level_id=Unbounded(shape=shape, dtype=torch.int64),
            shape=shape,
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(*shape, ACTION_DIM), dtype=torch.float32)
        self.reward_spec = Unbounded(shape=(*shape, 1), dtype=torch.float32)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*shape, 1), dtype=torch.bool),
            terminated=Categorical(2, shape=(*shape, 1), dtype=torch.bool),
            truncated=Categorical(2, shape=(*shape, 1), dtype=torch.bool),
            shape=shape,
        )

    @property
    def level_spec(self) -> Composite:
        """Spec of the levels this env accepts, shape ``[W, E]``."""
        return level_spec((self.num_workers, self.envs_per_worker))

    @property
    def num_envs(self) -> int:
        """Total env slots ``W * E``."""
        return self.num_workers * self.envs_per_worker

    # ------------------------------------------------------------------ what the actors hold
    @property
    def levels(self) -> BipedalLevel:
        """The levels the actors have loaded, ``BipedalLevel[W, E]`` (with ``resample_seeds``
        the seed is the current episode's)."""
        params, seeds = zip(*self._call("levels"), strict=True)
        return BipedalLevel(params=torch.from_numpy(np.stack(params)), seed=torch.from_numpy(np.stack(seeds)),
                            batch_size=list(self.batch_size))

    @property
    def level_ids(self) -> torch.Tensor:
        """Id of the level in each slot, ``int64[W, E]``, as the actors report it."""
        return torch.from_numpy(np.stack([ids for _, ids in self._call("state")]))

    def ping(self) -> None:
        """One no-op round trip to every actor (``benchmarks/bipedal_ray.py`` times it)."""
        self._call("ping")

    def _call(self, method: str, *per_actor_args: list, actors: list[int] | None = None) -> list:
        """``actor.method(*args)`` on ``actors`` (default all), one ``ray.get`` for all of them;
        ``per_actor_args``: one list per argument, an entry per called actor."""
        if self.is_closed:
            raise RuntimeError("RayBipedalEnv is closed")
        import ray

        actors = range(self.num_workers) if actors is None else actors
        refs = [getattr(self._actors[w], method).remote(*(arg[i] for arg in per_actor_args))
                for i, w in enumerate(actors)]
        return ray.get(refs)

    def _take_states(self, actors, states: list[tuple[np.ndarray, np.ndarray]]) -> None:
        """Copy the ``(observation [E, 24], level_id [E])`` of ``actors`` into this process's state."""
        obs = self._st.obs.copy()  # copy on write: outputs handed out earlier keep their values
        for w, (o, ids) in zip(actors, states, strict=True):
            obs[w] = o
            self._st.level_ids[w] = torch.tensor(ids)
        self._st.obs = obs

    # ------------------------------------------------------------------ EnvBase
    def _set_seed(self, seed: int | None) -> None:
        seeds = [None if seed is None else int(seed) + w for w in range(self.num_workers)]
        self._take_states(range(self.num_workers), self._call("set_seed", seeds))

    def _reset_output(self) -> TensorDictBase:
        shape = (self.num_workers, self.envs_per_worker, 1)
        source = {"observation": torch.from_numpy(self._st.obs.copy()), "level_id": self._st.level_ids.clone(),
                  "done": torch.zeros(shape, dtype=torch.bool), "terminated": torch.zeros(shape, dtype=torch.bool),
                  "truncated": torch.zeros(shape, dtype=torch.bool)}
        return TensorDict._new_unsafe(source, batch_size=self.batch_size)

    def _reset(self, tensordict: TensorDictBase | None, levels: BipedalLevel | None = None,
               level_ids: torch.Tensor | None = None, **kwargs) -> TensorDictBase:
        if kwargs:
            raise TypeError(f"RayBipedalEnv.reset got unexpected keyword arguments {sorted(kwargs)}")
        w, e = self.num_workers, self.envs_per_worker
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        mask = None if mask is None else mask.reshape(w, e).cpu()
        if levels is None:
            if level_ids is not None:
                raise ValueError("level_ids given without levels")
            if mask is None or self.level_source is None or not bool(mask.any()):
                self._restart(mask)  # a full restart, or AutoReplay in the actors
                return self._reset_output()
            # an auto-reset under a level source: draw the ended slots' levels here
            slots = mask.reshape(-1).nonzero().squeeze(-1)
            levels, level_ids = draw_levels(self.level_source, slots.numel(),
                                            lambda lv, ids: check_reset_levels(lv, slots, ids))
        mask = torch.ones(w, e, dtype=torch.bool) if mask is None else mask
        # raises before any actor changes
        _, levels, level_ids, self._st.next_level_id = worker_slot_levels(mask, levels, level_ids,
                                                                         self._st.next_level_id)
        self._load(mask, levels, level_ids)
        return self._reset_output()

    def _restart(self, mask: torch.Tensor | None) -> None:
        """Restart the slots of ``mask`` (``bool[W, E]``; ``None``: all) on their own levels."""
        if mask is None:
            actors, masks = list(range(self.num_workers)), [None] * self.num_workers
        else:
            actors = mask.any(-1).nonzero().squeeze(-1).tolist()  # only the actors with a slot to reset
            masks = list(mask.numpy()[actors])
        none = [None] * len(actors)
        self._take_states(actors, self._call("reset", masks, none, none, none, actors=actors))

    def _load(self, mask: torch.Tensor, levels: BipedalLevel, level_ids: torch.Tensor) -> None:
        """Send the checked ``levels`` / ``level_ids`` (``[k]``, flat slot order) of the slots of
        ``mask`` (``bool[W, E]``) to their actors; actors without such a slot are not called."""
        counts = mask.sum(-1)
        actors = counts.nonzero().squeeze(-1).tolist()
        ends = counts.cumsum(0).tolist()
        params, seeds, ids = levels.params.numpy(), levels.seed.numpy(), level_ids.numpy()
        cuts = [slice(ends[a] - int(counts[a]), ends[a]) for a in actors]
        self._take_states(actors, self._call("reset", list(mask.numpy()[actors]), [params[c] for c in cuts],
                                             [seeds[c] for c in cuts], [ids[c] for c in cuts], actors=actors))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        w, e = self.num_workers, self.envs_per_worker
        action = tensordict.get("action").detach().cpu()
        if action.shape != (w, e, ACTION_DIM):
            action = action.reshape(w, e, ACTION_DIM)
        if not bool(torch.isfinite(action).all()):  # before any walker moves, as BipedalLevelEnv
            bad = (~torch.isfinite(action)).any(-1).reshape(-1).nonzero().squeeze(-1).tolist()
            raise ValueError(f"action is NaN or infinite for env slots {bad}")
        action = action.numpy()
        obs, reward, terminated, truncated = (np.stack(x) for x in zip(*self._call("step", list(action)),
                                                                         strict=True))
        self._st.obs = obs
        done = terminated | truncated
        source = {"observation": torch.from_numpy(obs.copy()), "level_id": self._st.level_ids.clone(),
                  "done": torch.from_numpy(done), "terminated": torch.from_numpy(terminated),
                  "truncated": torch.from_numpy(truncated), "reward": torch.from_numpy(reward)}
        return TensorDict._new_unsafe(source, batch_size=self.batch_size)

    # ------------------------------------------------------------------ closing
    def close(self, *, raise_if_closed: bool = True) -> None:
        """Kill the actors (and the local Ray cluster this env started, with its last env)."""
        self._shutdown()
        self.is_closed = True

    def _shutdown(self) -> None:
        actors, self._actors = self.__dict__.get("_actors", []), []
        try:
            import ray

            for actor in actors:
                ray.kill(actor)
            _await_death(ray, actors)
            if self.__dict__.get("_owns_cluster", False):
                self._owns_cluster = False
                _LOCAL_CLUSTER["users"] -= 1
                if _LOCAL_CLUSTER["users"] == 0:
                    _LOCAL_CLUSTER["up"] = False
                    ray.shutdown()
        except Exception:  # at interpreter exit Ray may be gone already; its own atexit cleans up
            pass


def _await_death(ray: Any, actors: list, timeout_s: float = 30.0) -> None:
    """Return once every killed actor refuses calls, so ``close()`` has freed their CPUs.

    ``ray.kill`` is asynchronous: a call sent just after it may still run on the actor
    (seen in CI), so ping until each one fails with ``RayActorError``."""
    pending, deadline = list(actors), time.monotonic() + timeout_s
    while pending and time.monotonic() < deadline:
        alive = []
        for actor in pending:
            try:
                ray.get(actor.ping.remote(), timeout=max(deadline - time.monotonic(), 0.01))
                alive.append(actor)
            except ray.exceptions.RayActorError:
                pass
            except ray.exceptions.GetTimeoutError:
                alive.append(actor)
        pending = alive
        if pending:
            time.sleep(0.05)
    if pending:
        log.warning("RayBipedalEnv.close: %d killed actors still answer after %.0f s", len(pending), timeout_s)


def _connect(ray: Any, address: str | None, num_workers: int) -> bool:
    """Connect this process to Ray unless it is; True iff the env uses a local cluster that an
    env started (counted in :data:`_LOCAL_CLUSTER`)."""
    if ray.is_initialized():
        if _LOCAL_CLUSTER["up"]:
            _LOCAL_CLUSTER["users"] += 1
            return True
        return False
    _LOCAL_CLUSTER.update(up=False, users=0)  # someone shut ours down
    quiet = {"log_to_driver": False, "logging_level": logging.WARNING, "configure_logging": True}
    if address is not None or os.environ.get("RAY_ADDRESS"):
        ray.init(address=address, **quiet)
        return False
    ray.init(num_cpus=max(num_workers, os.cpu_count() or 1), include_dashboard=False, **quiet)
    _LOCAL_CLUSTER.update(up=True, users=1)
    return True
