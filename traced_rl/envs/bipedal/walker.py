"""`ParamBipedalWalker`: gymnasium's BipedalWalker on POET-style terrain built from a level.

Only the terrain changes. Physics, lidar, observation, reward, termination and rendering
are gymnasium's :class:`~gymnasium.envs.box2d.bipedal_walker.BipedalWalker`, untouched;
this subclass overrides ``_generate_terrain`` and ``reset`` (to seed the episode from the
level and give it a fresh Box2D world).

Terrain (spec §6.2), 200 points ``TERRAIN_STEP = 14/30`` m apart, a 20-point grass start
pad, then grass segments of 5..9 points, each followed by one obstacle drawn uniformly
among the *enabled* types (order stump, stairs, pit; a type is enabled iff the high end of
its parameter pair passes the spec §6.1 threshold), then grass again. With no enabled
type the whole track is grass.

* grass: ``v <- 0.8 v + 0.01 sign(H0 - y)``, after the pad ``v += U(-1, 1) / 30``,
  ``y += ground_roughness * v`` (roughness 1 is gymnasium's own normal terrain);
* pit: width ``w = 1 + U(low, high)`` steps between the left edges of its two walls,
  4 steps deep;
* stump: one step wide, on the ground, ``U(low, high)`` steps tall (skipped below 0.01);
* stairs: steps ``U(low, high)`` tall and 4 wide, up or down with probability 1/2, their
  number drawn from ``{0, .., round(stair_steps) - 1}`` (skipped below height 0.01).

Randomness: every ``reset`` replaces gymnasium's ``np_random`` with
``gymnasium.utils.seeding.np_random(level_seed)`` before gymnasium's reset runs, so the
terrain, the clouds and the hull's initial push ``U(-5, 5)`` all come from the level seed:
a level (params + seed) replays the identical episode for identical actions, as the
reference's ``reset_agent`` does. Each reset also builds a new ``b2World`` (the reference
does too): a reused world remembers earlier episodes in its broad phase, and replays then
drift apart after a few dozen steps. The draws for an all-grass level are gymnasium's, in
gymnasium's order, so ``params = [1, 0, 0, 0, 0, 0, 0, 1]`` with seed ``s`` reproduces
``BipedalWalker-v3`` reset with ``seed=s`` exactly (a test checks it). Terrains are not the
reference's for the same seed (it used numpy's legacy ``RandomState``).

Gymnasium's class has no time limit; :func:`make_walker` adds ``TimeLimit(2000)``.

:meth:`ParamBipedalWalker.step_floats` is gymnasium's ``step`` for an action of 4 Python
floats with the same Box2D calls and the same numbers, minus the numpy scalar calls
(``np.clip(np.abs(a), 0, 1)`` eight times a step, ~35 us of its ~150 us);
:class:`~traced_rl.envs.bipedal.env.BipedalLevelEnv` steps its walkers with it
(``tests/test_bipedal_rollout.py`` checks it against gymnasium's ``step``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import Box2D
import numpy as np
from gymnasium.envs.box2d import bipedal_walker as _bw
from gymnasium.utils import EzPickle, seeding
from gymnasium.wrappers import TimeLimit

from traced_rl.envs.bipedal.level import ACTIVATION_THRESHOLDS, EASY_LOW, check_params

__all__ = ["ParamBipedalWalker", "TerrainPlan", "plan_terrain", "make_walker", "MAX_EPISODE_STEPS"]

TERRAIN_STEP = _bw.TERRAIN_STEP
TERRAIN_LENGTH = _bw.TERRAIN_LENGTH
TERRAIN_HEIGHT = _bw.TERRAIN_HEIGHT
TERRAIN_GRASS = _bw.TERRAIN_GRASS
TERRAIN_STARTPAD = _bw.TERRAIN_STARTPAD
SCALE = _bw.SCALE

#: TimeLimit of the training and custom test envs (reference registration)
MAX_EPISODE_STEPS = 2000
PIT_DEPTH = 4  # steps
STUMP_WIDTH = 1  # reference: randint(1, 2), numpy's exclusive bound
STAIR_WIDTH = 4  # reference: randint(4, 5)
MIN_HEIGHT = 0.01  # steps; lower stumps / stairs are skipped (a flat box is no Box2D polygon)

_GRASS, _STUMP, _STAIRS, _PIT = "grass", "stump", "stairs", "pit"
# gymnasium's lidar ray ends, relative to the hull: the same expressions, computed once
_LIDAR_DX = tuple(math.sin(1.5 * i / 10.0) * _bw.LIDAR_RANGE for i in range(10))
_LIDAR_DY = tuple(math.cos(1.5 * i / 10.0) * _bw.LIDAR_RANGE for i in range(10))
_SPEEDS = (_bw.SPEED_HIP, _bw.SPEED_KNEE, _bw.SPEED_HIP, _bw.SPEED_KNEE)
_OBSTACLE_ORDER = (_STUMP, _STAIRS, _PIT)
_UINT64 = (1 << 64) - 1


@dataclass
class TerrainPlan:
    """The terrain of one episode, before it becomes Box2D bodies.

    Attributes:
        x, y: the ground polyline, ``TERRAIN_LENGTH`` points each (metres).
        polygons: the obstacle boxes (pit walls, stumps, stair steps), 4 vertices each.
        obstacles: one record per obstacle segment, in track order: ``kind`` (``"pit"``,
            ``"stump"``, ``"stairs"``), ``index`` (its first polyline point) and its drawn
            sizes in terrain steps (``width`` for pits; ``height`` for stumps; ``height``,
            ``steps``, ``slope`` for stairs).
    """

    x: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)
    polygons: list[list[tuple[float, float]]] = field(default_factory=list)
    obstacles: list[dict] = field(default_factory=list)


def _pairs(params: Sequence[float]) -> tuple[float, tuple[float, float], tuple[float, float], tuple[float, float], int]:
    p = [float(v) for v in params]
    return (
        p[0],
        (min(p[1], p[2]), max(p[1], p[2])),
        (min(p[3], p[4]), max(p[3], p[4])),
        (min(p[5], p[6]), max(p[5], p[6])),
        int(round(p[7])),
    )


def enabled_obstacles(params: Sequence[float]) -> tuple[str, ...]:
    """The obstacle types a level generates, in the draw order (stump, stairs, pit)."""
    _, pit, stump, stair, _ = _pairs(params)
    on = {
        _STUMP: stump[1] >= ACTIVATION_THRESHOLDS["stump_height"],
        _STAIRS: stair[1] >= ACTIVATION_THRESHOLDS["stair_height"],
        _PIT: pit[1] >= ACTIVATION_THRESHOLDS["pit_gap"],
    }
    return tuple(k for k in _OBSTACLE_ORDER if on[k])


def _box(x0: float, x1: float, y0: float, y1: float) -> list[tuple[float, float]]:
    return [(x0, y1), (x1, y1), (x1, y0), (x0, y0)]


def plan_terrain(params: Sequence[float], rng: np.random.Generator) -> TerrainPlan:
    """Build the terrain of one episode from 8 level parameters and a numpy generator.

    A state machine over the ``TERRAIN_LENGTH`` points, as in gymnasium's generator: a
    segment's first point (``first``) keeps the current height and sets the segment up;
    ``left`` counts the points still to go in the segment.
    """
    roughness, pit_gap, stump_h, stair_h, stair_steps = _pairs(params)
    kinds = enabled_obstacles(params)
    plan = TerrainPlan()
    state, first, left = _GRASS, False, TERRAIN_STARTPAD
    y, velocity = TERRAIN_HEIGHT, 0.0
    base_y = 0.0  # height where the current pit / stairs started
    pit_shift = 0.0  # how far the pit's last point moves left onto its right wall
    steps = slope = 0
    height = 0.0
    for i in range(TERRAIN_LENGTH):
        x = i * TERRAIN_STEP
        if state == _GRASS and not first:
            velocity = 0.8 * velocity + 0.01 * np.sign(TERRAIN_HEIGHT - y)
            if i > TERRAIN_STARTPAD:
                velocity += rng.uniform(-1, 1) / SCALE
            y += roughness * velocity
        elif state == _PIT and first:
            width = 1.0 + rng.uniform(*pit_gap)
            span = math.ceil(width)
            pit_shift = span - width
            base_y = y
            bottom = y - PIT_DEPTH * TERRAIN_STEP
            plan.polygons.append(_box(x, x + TERRAIN_STEP, bottom, y))
            right = x + width * TERRAIN_STEP
            plan.polygons.append(_box(right, right + TERRAIN_STEP, bottom, y))
            plan.obstacles.append({"kind": _PIT, "index": i, "width": width})
            # span points at the bottom, then one back up: together with this one, span + 2
            left = span + 2
        elif state == _PIT:
            y = base_y - PIT_DEPTH * TERRAIN_STEP if left > 1 else base_y
            if left == 1:
                x -= pit_shift * TERRAIN_STEP  # the rim point sits on the right wall's far edge
        elif state == _STUMP and first:
            height = rng.uniform(*stump_h)
            if height > MIN_HEIGHT:
                plan.polygons.append(_box(x, x + STUMP_WIDTH * TERRAIN_STEP, y, y + height * TERRAIN_STEP))
                plan.obstacles.append({"kind": _STUMP, "index": i, "height": height})
            # the segment keeps its drawn grass length, flat
        elif state == _STAIRS and first:
            height = rng.uniform(*stair_h)
            slope = 1 if rng.random() > 0.5 else -1
            steps = int(rng.integers(0, stair_steps)) if stair_steps > 0 else 0
            base_y = y
            if height > MIN_HEIGHT:
                for s in range(steps):
                    top = y + s * height * slope * TERRAIN_STEP
                    x0 = x + s * STAIR_WIDTH * TERRAIN_STEP
                    plan.polygons.append(_box(x0, x0 + STAIR_WIDTH * TERRAIN_STEP, top - height * TERRAIN_STEP, top))
                plan.obstacles.append({"kind": _STAIRS, "index": i, "height": height, "steps": steps, "slope": slope})
                left = steps * STAIR_WIDTH + 1
            else:
                height = 0.0  # flat for the drawn grass length
        elif state == _STAIRS:
            # the polyline follows the step tops going up and the step bottoms going down,
            # so it always lies inside the boxes
            done_points = steps * STAIR_WIDTH - left
            n = done_points // STAIR_WIDTH if height > 0 else 0
            y = base_y + (n * slope - (1 if slope < 0 and height > 0 else 0)) * height * TERRAIN_STEP

        first = False
        plan.x.append(x)
        plan.y.append(y)
        left -= 1
        if left == 0:
            left = int(rng.integers(TERRAIN_GRASS // 2, TERRAIN_GRASS))
            if state == _GRASS and kinds:
                state = kinds[int(rng.integers(0, len(kinds)))]
            else:
                state = _GRASS
            first = True
    return plan


class ParamBipedalWalker(_bw.BipedalWalker):
    """Gymnasium's BipedalWalker whose terrain comes from a level (see the module doc).

    Args:
        params: the 8 level parameters (:data:`~traced_rl.envs.bipedal.level.PARAM_NAMES`
            order); default: the EASY lower corner (flat, 1-1.8-step pits, 0.4-step stumps,
            no stair steps).
        seed: the terrain seed (any int; read modulo 2**64).
        render_mode: as gymnasium's (``None``, ``"rgb_array"``, ``"human"``).

    ``reset(seed=s)`` makes ``s`` the level's terrain seed; ``reset(options={"params": p,
    "seed": s})`` loads a new level. The terrain of the last reset is in :attr:`plan`.
    """

    def __init__(self, params: Sequence[float] | None = None, seed: int = 0, render_mode: str | None = None):
        super().__init__(render_mode=render_mode, hardcore=False)
        EzPickle.__init__(self, params, seed, render_mode)
        self.plan: TerrainPlan | None = None
        self.set_level(EASY_LOW.tolist() if params is None else params, seed)

    def set_level(self, params: Sequence[float] | np.ndarray, seed: int) -> None:
        """Load a level; it takes effect at the next ``reset``.

        Raises:
            ValueError: a parameter is NaN, out of its FULL range, or there are not 8.
        """
        self.level_params = check_params(params).tolist()
        self.level_seed = int(seed)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start the level's episode; ``seed`` / ``options`` may load a new level first.

        Returns:
            ``(observation float32[24], info)`` as gymnasium's.
        """
        options = dict(options or {})
        if seed is not None or "params" in options or "seed" in options:
            new_seed = options.pop("seed", seed)
            self.set_level(options.pop("params", self.level_params),
                           self.level_seed if new_seed is None else new_seed)
        # every episode of a level draws the same numbers: terrain, clouds, initial push
        self._np_random, self._np_random_seed = seeding.np_random(self.level_seed & _UINT64)
        # and runs in a fresh Box2D world: a reused one keeps its broad-phase tree and
        # proxy ids, which reorders contacts, so the same level would not replay bit-exactly
        self._destroy()
        self.world = Box2D.b2World()
        return super().reset(seed=None, options=options or None)

    def step_floats(self, action: Sequence[float]):
        """Gymnasium's ``step`` for ``action`` = 4 finite Python floats, with the same result.

        The same Box2D calls in the same order and the same double-precision arithmetic as
        ``BipedalWalker.step`` (``gymnasium`` 1.x, ``control_speed = False``), with Python's
        ``min(abs(a), 1.0)`` and a comparison for ``np.clip(np.abs(a), 0, 1)`` and
        ``np.sign(a)`` (identical for finite floats, ``-0.0`` included) and the lidar's ray
        offsets computed once. Anything else (numpy actions, NaN, ``render_mode="human"``)
        goes to gymnasium's ``step``.

        Returns:
            ``(observation float32[24], reward, terminated, False, {})`` as gymnasium's.
        """
        if self.render_mode == "human" or len(action) != 4 or not all(type(a) is float for a in action) \
                or not math.isfinite(action[0] + action[1] + action[2] + action[3]):
            return super().step(action)
        assert self.hull is not None
        clipped = [a if a <= 1.0 else 1.0 for a in map(abs, action)]  # np.clip(np.abs(a), 0, 1)
        torque = _bw.MOTORS_TORQUE
        for joint, a, c, speed in zip(self.joints, action, clipped, _SPEEDS, strict=True):
            joint.motorSpeed = float(speed * (1.0 if a > 0 else (-1.0 if a < 0 else 0.0)))  # np.sign(a)
            joint.maxMotorTorque = float(torque * c)

        self.world.Step(1.0 / _bw.FPS, 6 * 30, 2 * 30)

        hull, joints, lidar = self.hull, self.joints, self.lidar
        pos = hull.position
        vel = hull.linearVelocity
        x0, y0 = pos[0], pos[1]
        for i in range(10):
            ray = lidar[i]
            ray.fraction = 1.0
            ray.p1 = pos
            ray.p2 = (x0 + _LIDAR_DX[i], y0 - _LIDAR_DY[i])
            self.world.RayCast(ray, ray.p1, ray.p2)

        fps, speed_hip, speed_knee = _bw.FPS, _bw.SPEED_HIP, _bw.SPEED_KNEE
        state = [
            hull.angle,
            2.0 * hull.angularVelocity / fps,
            0.3 * vel.x * (_bw.VIEWPORT_W / SCALE) / fps,
            0.3 * vel.y * (_bw.VIEWPORT_H / SCALE) / fps,
            joints[0].angle,
            joints[0].speed / speed_hip,
            joints[1].angle + 1.0,
            joints[1].speed / speed_knee,
            1.0 if self.legs[1].ground_contact else 0.0,
            joints[2].angle,
            joints[2].speed / speed_hip,
            joints[3].angle + 1.0,
            joints[3].speed / speed_knee,
            1.0 if self.legs[3].ground_contact else 0.0,
        ]
        state += [ray.fraction for ray in lidar]

        self.scroll = pos.x - _bw.VIEWPORT_W / SCALE / 5
        shaping = 130 * pos[0] / SCALE
        shaping -= 5.0 * abs(state[0])
        reward = 0
        if self.prev_shaping is not None:
            reward = shaping - self.prev_shaping
        self.prev_shaping = shaping
        for c in clipped:
            reward -= 0.00035 * torque * c

        terminated = False
        if self.game_over or pos[0] < 0:
            reward = -100
            terminated = True
        if pos[0] > (TERRAIN_LENGTH - TERRAIN_GRASS) * TERRAIN_STEP:
            terminated = True
        return np.array(state, dtype=np.float32), reward, terminated, False, {}

    def _generate_terrain(self, hardcore: bool) -> None:
        """Turn :func:`plan_terrain` into Box2D bodies and the render polygons (gymnasium's layout)."""
        plan = self.plan = plan_terrain(self.level_params, self.np_random)
        self.terrain = []
        for poly in plan.polygons:
            self.fd_polygon.shape.vertices = poly
            body = self.world.CreateStaticBody(fixtures=self.fd_polygon)
            body.color1, body.color2 = (255, 255, 255), (153, 153, 153)
            self.terrain.append(body)
        self.terrain_x, self.terrain_y = plan.x, plan.y
        self.terrain_poly = []
        for i in range(TERRAIN_LENGTH - 1):
            edge = [(plan.x[i], plan.y[i]), (plan.x[i + 1], plan.y[i + 1])]
            self.fd_edge.shape.vertices = edge
            body = self.world.CreateStaticBody(fixtures=self.fd_edge)
            color = (76, 255 if i % 2 == 0 else 204, 76)
            body.color1 = body.color2 = color
            self.terrain.append(body)
            self.terrain_poly.append((edge + [(edge[1][0], 0), (edge[0][0], 0)], (102, 153, 76)))
        self.terrain.reverse()

    @property
    def terrain_vertices(self) -> tuple[np.ndarray, list[np.ndarray]]:
        """The Box2D terrain as built: polyline ``float64[L, 2]`` and obstacle boxes ``[4, 2]`` each."""
        line = np.array([self.terrain_x, self.terrain_y], dtype=np.float64).T
        boxes = []
        for body in self.terrain:
            shape = body.fixtures[0].shape
            if isinstance(shape, _bw.polygonShape):
                boxes.append(np.array([tuple(body.transform * v) for v in shape.vertices], dtype=np.float64))
        return line, boxes


def make_walker(params: Sequence[float] | None = None, seed: int = 0, *,
                max_episode_steps: int = MAX_EPISODE_STEPS, render_mode: str | None = None) -> TimeLimit:
    """A :class:`ParamBipedalWalker` under gymnasium's ``TimeLimit`` (2000 steps, truncation)."""
    return TimeLimit(ParamBipedalWalker(params, seed, render_mode=render_mode), max_episode_steps)
