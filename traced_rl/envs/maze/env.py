"""`MazeEnv`: a batched, tensor-native MiniGrid maze as a TorchRL ``EnvBase``.

All ``num_envs`` slots step together with tensor ops (no Python loop over envs), on
CPU or CUDA. Dynamics, reward and observation follow MiniGrid 3.x (the tests check
them against gymnasium's ``minigrid`` package):

* actions: 0 left, 1 right, 2 forward, 3 pickup, 4 drop, 5 toggle, 6 done; only the
  first three act; forward into a wall is a no-op, forward onto the goal ends the
  episode (``terminated``) with reward ``1 - 0.9 * step_count / max_steps``;
* ``truncated`` once ``step_count >= max_steps`` (as MiniGrid, also on the step that
  reaches the goal);
* ``image``: ``uint8[V, V, 3]`` egocentric view in MiniGrid's ``(type, colour, state)``
  encoding and axis order (``image[x, y]``, agent at ``[V // 2, V - 1]`` looking towards
  ``y = 0``): unseen (0,0,0), empty (1,0,0), wall (2,5,0), goal (8,1,0); cells outside
  the grid are walls; the agent's own cell reads empty. Walls are see-through unless
  ``occlusion=True`` (MiniGrid's ``see_through_walls=False`` visibility rule);
* ``direction``: int64 in 0..3 (0 east, 1 south, 2 west, 3 north), as MiniGrid's
  ``obs["direction"]``; one-hot it in the policy if you need to;
* ``level_id``: int64 id of the level in each slot, so scores can be attributed.

Levels go in through reset keyword arguments::

    env.reset(levels=MazeLevel[n], level_ids=tensor[n])             # all slots (n = num_envs)
    env.reset(TensorDict({"_reset": mask}, [num_envs]), levels=...)  # only the masked slots

and TorchRL's auto-reset after ``done`` (which only passes ``_reset``) restarts the *same*
level in that slot ("AutoReplay"), or, with a level source set
(:func:`~traced_rl.envs.level_source.use_level_source`), loads a level drawn from it. Until
levels are loaded the env plays empty rooms drawn from its seed
(:class:`~traced_rl.envs.maze.generators.EmptyRoomGenerator`).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data.tensor_specs import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs.common import EnvBase

from traced_rl.envs.level_source import LevelSource, draw_levels
from traced_rl.envs.maze.generators import EmptyRoomGenerator
from traced_rl.envs.maze.level import DIR_TO_VEC, MazeLevel, view_offsets

__all__ = ["MazeEnv", "NUM_ACTIONS", "Actions"]

NUM_ACTIONS = 7


class Actions:
    """MiniGrid's action ids."""

    left, right, forward, pickup, drop, toggle, done = range(7)


# cell codes in the padded grid, and their MiniGrid (type, colour, state) encoding
_EMPTY, _WALL, _GOAL, _UNSEEN = 0, 1, 2, 3
_ENCODING = torch.tensor([[1, 0, 0], [2, 5, 0], [8, 1, 0], [0, 0, 0]], dtype=torch.uint8)


class _State:
    """Per-slot tensors of a MazeEnv (a plain object: attribute writes stay cheap)."""

    __slots__ = ("cells", "walls", "start", "start_dir", "goal", "pos", "dir", "steps", "level_id")


class MazeEnv(EnvBase):
    """Batched MiniGrid-style maze with levels loaded through ``reset``.

    Args:
        num_envs: number of slots, the env's ``batch_size = [num_envs]``.
        size: grid side including the border (15 = 13x13 interior), or ``(height, width)``;
            one size per env instance, up to 101.
        view_size: side of the egocentric view (odd, >= 3). Default 5.
        max_steps: episode step limit. Default 250 (the paper's training mazes).
        occlusion: walls block sight (MiniGrid ``see_through_walls=False``). Default False.
        randomize_start_dir: draw a uniform start direction whenever a level is loaded
            (explicitly or from a level source), as the reference code does (spec §4.5);
            auto-replays keep the drawn direction, and :attr:`levels` reports it. Default
            False: the level's own ``agent_dir`` is used, so a replay is an exact replay.
        device: where state and outputs live.
        seed: seed of the env's ``torch.Generator`` (default levels, start directions).
    """

    batch_locked = True
    #: where auto-resets take the next level from (``None``: the slot's own level); set it
    #: with :func:`~traced_rl.envs.level_source.use_level_source`
    level_source: LevelSource | None = None

    def __init__(
        self,
        num_envs: int = 1,
        size: int | tuple[int, int] = 15,
        *,
        view_size: int = 5,
        max_steps: int = 250,
        occlusion: bool = False,
        randomize_start_dir: bool = False,
        device: torch.device | str = "cpu",
        seed: int | None = None,
    ):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        h, w = (size, size) if isinstance(size, int) else tuple(size)
        if not (3 <= h <= 101 and 3 <= w <= 101):
            raise ValueError(f"size must be within 3..101 per side, got {h}x{w}")
        if view_size < 3 or view_size % 2 == 0:
            raise ValueError(f"view_size must be odd and >= 3, got {view_size}")
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.num_envs = num_envs
        self.height, self.width = h, w
        self.view_size = view_size
        self.max_steps = max_steps
        self.occlusion = occlusion
        self.randomize_start_dir = randomize_start_dir
        p = self._pad = view_size - 1  # walls of padding: the view never leaves the array
        self._padded_w = wp = w + 2 * p
        dev = self.device

        # views and moves as offsets in the flattened padded grid
        off = view_offsets(view_size)
        self._view_delta = (off[..., 1] * wp + off[..., 0]).reshape(4, view_size * view_size).to(dev)
        self._agent_view_cell = (view_size // 2) * view_size + view_size - 1
        fwd_delta = DIR_TO_VEC[:, 1] * wp + DIR_TO_VEC[:, 0]
        # per (action, direction): new direction and forward offset (0 unless "forward")
        new_dir = torch.arange(4).expand(NUM_ACTIONS, 4).clone()
        new_dir[Actions.left] = (torch.arange(4) - 1) % 4
        new_dir[Actions.right] = (torch.arange(4) + 1) % 4
        move_delta = torch.zeros(NUM_ACTIONS, 4, dtype=torch.int64)
        move_delta[Actions.forward] = fwd_delta
        self._new_dir = new_dir.flatten().to(dev)
        self._move_delta = move_delta.flatten().to(dev)
        self._encoding = _ENCODING.to(dev)
        self._arange = torch.arange(num_envs, device=dev)
        self._make_specs()

        n = num_envs
        st = self._s = _State()
        st.cells = torch.zeros(n, (h + 2 * p) * wp, dtype=torch.uint8, device=dev)
        st.walls = torch.zeros(n, h, w, dtype=torch.bool, device=dev)
        st.start = torch.zeros(n, dtype=torch.int64, device=dev)  # flat padded index
        st.start_dir = torch.zeros(n, dtype=torch.int64, device=dev)
        st.goal = torch.zeros(n, 2, dtype=torch.int64, device=dev)
        st.pos = torch.zeros(n, dtype=torch.int64, device=dev)  # flat padded index
        st.dir = torch.zeros(n, dtype=torch.int64, device=dev)
        st.steps = torch.zeros(n, dtype=torch.int64, device=dev)
        st.level_id = torch.zeros(n, dtype=torch.int64, device=dev)
        self._next_level_id = 0
        self._rng = torch.Generator(device=dev)
        self._set_seed(seed)

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        n, v, h, w, dev = self.num_envs, self.view_size, self.height, self.width, self.device
        self.observation_spec = Composite(
            image=Bounded(0, 10, shape=(n, v, v, 3), dtype=torch.uint8, device=dev),
            direction=Categorical(4, shape=(n,), dtype=torch.int64, device=dev),
            level_id=Unbounded(shape=(n,), dtype=torch.int64, device=dev),
            shape=(n,),
            device=dev,
        )
        self.action_spec = Categorical(NUM_ACTIONS, shape=(n,), dtype=torch.int64, device=dev)
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32, device=dev)
        self.done_spec = Composite(
            done=Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev),
            terminated=Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev),
            truncated=Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev),
            shape=(n,),
            device=dev,
        )
        pos_high = torch.tensor([w - 1, h - 1], dtype=torch.int64, device=dev).expand(n, 2)
        #: spec of the level parameters this env accepts (one :class:`MazeLevel` per slot)
        self.level_spec = Composite(
            walls=Binary(n=w, shape=(n, h, w), dtype=torch.bool, device=dev),
            agent_pos=Bounded(torch.zeros_like(pos_high), pos_high, shape=(n, 2), dtype=torch.int64, device=dev),
            agent_dir=Categorical(4, shape=(n,), dtype=torch.int64, device=dev),
            goal_pos=Bounded(torch.zeros_like(pos_high), pos_high, shape=(n, 2), dtype=torch.int64, device=dev),
            shape=(n,),
            device=dev,
        )

    # ------------------------------------------------------------------ seeding
    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            self._rng.seed()
        else:
            self._rng.manual_seed(int(seed))
        if getattr(self, "_default_levels", True):
            # until the user loads levels, the env plays empty rooms drawn from its seed
            gen = EmptyRoomGenerator((self.height, self.width), generator=self._rng, device=self.device)
            self._load(self._arange, gen.sample(self.num_envs), None)
            self._start_episodes(self._arange)
            self._default_levels = True

    # ------------------------------------------------------------------ levels
    def _to_xy(self, flat: torch.Tensor) -> torch.Tensor:
        p, wp = self._pad, self._padded_w
        return torch.stack([flat % wp - p, flat // wp - p], -1)

    @property
    def levels(self) -> MazeLevel:
        """The levels currently loaded, ``MazeLevel[num_envs]`` (a copy)."""
        st = self._s
        return MazeLevel(
            walls=st.walls.clone(),
            agent_pos=self._to_xy(st.start),
            agent_dir=st.start_dir.clone(),
            goal_pos=st.goal.clone(),
            batch_size=[self.num_envs],
        )

    @property
    def level_ids(self) -> torch.Tensor:
        """Id of the level in each slot, ``int64[num_envs]`` (a copy)."""
        return self._s.level_id.clone()

    @property
    def agent_pos(self) -> torch.Tensor:
        """Current agent cells ``(x, y)``, ``int64[num_envs, 2]``."""
        return self._to_xy(self._s.pos)

    @property
    def agent_dir(self) -> torch.Tensor:
        """Current agent directions, ``int64[num_envs]`` (a copy)."""
        return self._s.dir.clone()

    @property
    def step_count(self) -> torch.Tensor:
        """Steps taken in the current episodes, ``int64[num_envs]`` (a copy)."""
        return self._s.steps.clone()

    def _check_levels(self, levels, slots: torch.Tensor, level_ids) -> tuple[MazeLevel, torch.Tensor | None]:
        """Validate levels for ``slots``; raise ``ValueError`` naming field and env slots."""
        if not isinstance(levels, MazeLevel):
            raise ValueError(f"levels must be a MazeLevel, got {type(levels).__name__}")
        if levels.batch_dims == 0:
            levels = levels.unsqueeze(0)
        k = slots.numel()
        if levels.batch_dims != 1 or levels.shape[0] != k:
            raise ValueError(
                f"levels has batch shape {tuple(levels.batch_size)} but {k} env slots are being reset"
            )
        try:
            levels.validate(expected_shape=(self.height, self.width))
        except ValueError as err:
            if "batch indices" not in str(err):
                raise
            # re-run the per-level checks to name env slots rather than batch positions
            for field, mask in levels.invalid_mask().items():
                if mask.any():
                    bad = slots.cpu()[mask.cpu()].tolist()
                    raise ValueError(f"invalid level: {field} for env slots {bad}") from None
            raise
        if level_ids is not None:
            level_ids = torch.as_tensor(level_ids)
            if level_ids.dtype != torch.int64 or level_ids.shape != (k,):
                raise ValueError(
                    f"level_ids must be int64 of shape ({k},), got {level_ids.dtype} {tuple(level_ids.shape)}"
                )
        return levels.to(self.device), level_ids

    def _load(self, slots: torch.Tensor, levels: MazeLevel, level_ids: torch.Tensor | None) -> None:
        k = slots.numel()
        if level_ids is None:
            level_ids = torch.arange(self._next_level_id, self._next_level_id + k, dtype=torch.int64)
            self._next_level_id += k
        elif k:
            self._next_level_id = max(self._next_level_id, int(level_ids.max()) + 1)
        h, w, p, wp = self.height, self.width, self._pad, self._padded_w
        cells = torch.full((k, h + 2 * p, wp), _WALL, dtype=torch.uint8, device=self.device)
        cells[:, p : p + h, p : p + w] = levels.walls.to(torch.uint8) * _WALL
        ar = torch.arange(k, device=self.device)
        cells[ar, levels.goal_pos[:, 1] + p, levels.goal_pos[:, 0] + p] = _GOAL
        st = self._s
        st.cells[slots] = cells.flatten(1)
        st.walls[slots] = levels.walls
        st.start[slots] = (levels.agent_pos[:, 1] + p) * wp + levels.agent_pos[:, 0] + p
        st.goal[slots] = levels.goal_pos
        if self.randomize_start_dir:
            st.start_dir[slots] = torch.randint(0, 4, (k,), generator=self._rng, device=self.device)
        else:
            st.start_dir[slots] = levels.agent_dir
        st.level_id[slots] = level_ids.to(self.device)

    def _start_episodes(self, slots: torch.Tensor) -> None:
        st = self._s
        st.pos[slots] = st.start[slots]
        st.dir[slots] = st.start_dir[slots]
        st.steps[slots] = 0

    # ------------------------------------------------------------------ observation
    def _observe(self, slots: torch.Tensor | None = None) -> torch.Tensor:
        """The egocentric ``image`` of every slot (or of ``slots``), ``uint8[N, V, V, 3]``."""
        st, v = self._s, self.view_size
        pos, dirs, cells = st.pos, st.dir, st.cells
        if slots is not None:
            pos, dirs, cells = pos[slots], dirs[slots], cells[slots]
        # index_select rather than fancy indexing: 3-5x faster on CPU for these small tables
        code = cells.gather(1, pos.unsqueeze(1) + self._view_delta.index_select(0, dirs))  # [N, V*V]
        code[:, self._agent_view_cell] = _EMPTY  # MiniGrid shows the agent's own cell as empty
        if self.occlusion:
            code = code.view(-1, v, v)
            code = torch.where(self._visible(code == _WALL), code, torch.tensor(_UNSEEN, dtype=code.dtype))
        return self._encoding.index_select(0, code.reshape(-1).long()).view(-1, v, v, 3)

    def _visible(self, opaque: torch.Tensor) -> torch.Tensor:
        """MiniGrid's ``Grid.process_vis`` on view cells ``[N, i=x, j=y]``, batched over envs.

        Rows are scanned from the agent's row (``j = V-1``) forwards; within a row,
        sight spreads sideways through see-through cells, and every visible see-through
        cell lights its three neighbours in the next row.
        """
        v = self.view_size
        clear = ~opaque
        mask = torch.zeros_like(opaque)
        mask[:, v // 2, v - 1] = True
        for j in range(v - 1, -1, -1):
            row, tr = mask[:, :, j], clear[:, :, j]
            for i in range(v - 1):
                row[:, i + 1] |= row[:, i] & tr[:, i]
            for i in range(v - 1, 0, -1):
                row[:, i - 1] |= row[:, i] & tr[:, i]
            if j > 0:
                lit = row & tr
                up = mask[:, :, j - 1]
                up |= lit
                up[:, :-1] |= lit[:, 1:]
                up[:, 1:] |= lit[:, :-1]
        return mask

    def _output(self, reward, terminated, truncated) -> TensorDictBase:
        st = self._s
        source = {
            "image": self._observe(),
            "direction": st.dir.clone(),
            "level_id": st.level_id.clone(),
            "done": terminated | truncated,
            "terminated": terminated,
            "truncated": truncated,
        }
        if reward is not None:
            source["reward"] = reward
        return TensorDict._new_unsafe(source, batch_size=self.batch_size, device=self.device)

    # ------------------------------------------------------------------ EnvBase
    def _reset(self, tensordict: TensorDictBase | None, levels: MazeLevel | None = None,
               level_ids: torch.Tensor | None = None, **kwargs) -> TensorDictBase:
        if kwargs:
            raise TypeError(f"MazeEnv.reset got unexpected keyword arguments {sorted(kwargs)}")
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        if mask is None:
            slots = self._arange
        else:
            slots = mask.reshape(self.num_envs).nonzero().squeeze(-1)
        if levels is not None:
            levels, level_ids = self._check_levels(levels, slots, level_ids)  # raises before any change
            self._load(slots, levels, level_ids)
            self._default_levels = False
        elif level_ids is not None:
            raise ValueError("level_ids given without levels")
        if mask is not None and levels is None and slots.numel():
            self._restart(slots)  # an auto-reset: a level-source draw or the slot's own level
        else:
            self._start_episodes(slots)
        zeros = torch.zeros(self.num_envs, 1, dtype=torch.bool, device=self.device)
        return self._output(None, zeros, zeros.clone())

    def maybe_reset(self, tensordict: TensorDictBase) -> TensorDictBase:
        """AutoReplay fast path of :meth:`EnvBase.maybe_reset`, with the same result.

        TorchRL's generic path resets, rebuilds every key for all slots and merges old and
        new with ``where`` (about half of a step's time at 1024 envs). Here the done slots
        restart their level, only their observations are recomputed, and every key the env
        does not own is zeroed in the reset slots, exactly as the generic merge (``pad=0``)
        does.
        ``tests/test_env.py`` checks the two paths give identical tensordicts.
        """
        done = tensordict.get("done", None)
        if done is None or tensordict.get("_reset", None) is not None or self.level_source is not None:
            return super().maybe_reset(tensordict)
        if not bool(done.any()):
            return tensordict
        reset = done.reshape(self.num_envs)
        slots = reset.nonzero().squeeze(-1)
        self._start_episodes(slots)
        st = self._s
        image = tensordict.get("image").clone()
        image[slots] = self._observe(slots)  # only the reset slots' views changed
        false = torch.zeros_like(done)
        fresh = TensorDict._new_unsafe(
            {
                "image": image,
                "direction": torch.where(reset, st.dir, tensordict.get("direction")),
                "level_id": torch.where(reset, st.level_id, tensordict.get("level_id")),
                "done": false,
                "terminated": false.clone(),
                "truncated": false.clone(),
            },
            batch_size=self.batch_size,
            device=self.device,
        )
        rest = tensordict.exclude(*fresh.keys())
        if not rest.is_empty():
            fresh.update(rest.masked_fill(reset, 0))
        return fresh

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        if action.shape != (self.num_envs,):
            action = action.reshape(self.num_envs)
        if action.dtype.is_floating_point or action.dtype == torch.bool:
            raise ValueError(f"action must be an integer tensor, got {action.dtype}")
        lo, hi = torch.aminmax(action)
        if lo.item() < 0 or hi.item() >= NUM_ACTIONS:
            bad = ((action < 0) | (action >= NUM_ACTIONS)).nonzero().squeeze(-1).tolist()
            raise ValueError(f"action out of range 0..{NUM_ACTIONS - 1} for env slots {bad}")
        return self._output(*self._advance(action))

    def _advance(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Every slot's dynamics for ``action int64[N]`` (already checked): ``reward float[N, 1]``,
        ``terminated bool[N, 1]``, ``truncated bool[N, 1]``. Shared by :meth:`_step` and
        :class:`~traced_rl.envs.maze.rollout.MazeRollout`."""
        st = self._s
        key = action * 4 + st.dir
        fwd = st.pos + self._move_delta.index_select(0, key)
        fwd_code = st.cells.gather(1, fwd.unsqueeze(1)).squeeze(1)
        move = (action == Actions.forward) & (fwd_code != _WALL)
        st.pos = torch.where(move, fwd, st.pos)
        st.dir = self._new_dir.index_select(0, key)
        st.steps = st.steps + 1
        terminated = (move & (fwd_code == _GOAL)).unsqueeze(-1)
        steps = st.steps.unsqueeze(-1)
        reward = (1.0 - steps * (0.9 / self.max_steps)) * terminated
        return reward, terminated, steps >= self.max_steps

    def _restart(self, slots: torch.Tensor) -> None:
        """The auto-reset of ``slots`` (``int64[k]``, ``k >= 1``): under a level source they load
        freshly drawn levels, otherwise they replay their own."""
        if self.level_source is not None:
            levels, level_ids = draw_levels(self.level_source, slots.numel(),
                                            lambda lv, ids: self._check_levels(lv, slots, ids))
            self._load(slots, levels, level_ids)
            self._default_levels = False
        self._start_episodes(slots)
