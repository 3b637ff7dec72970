"""Tests of traced_rl.envs.maze.render: pixels, grids, files, episodes, CLI."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from traced_rl.envs.maze.env import MazeEnv
from traced_rl.envs.maze.level import MazeLevel
from traced_rl.envs.maze.render import (
    level_grid,
    render_episode,
    render_level,
    render_levels,
    save_gif,
    save_level_grid,
    view_cells,
)

iio = pytest.importorskip("imageio.v3")

T = 8  # tile size used throughout
LAYOUT = """
#######
#A....#
#.#...#
#.....#
#...#.#
#....G#
#######
"""
DIRS = [(1, 0), (0, 1), (-1, 0), (0, -1)]  # east, south, west, north as (dx, dy)


@pytest.fixture
def level() -> MazeLevel:
    return MazeLevel.from_text(LAYOUT)


def centre(img: np.ndarray, x: int, y: int) -> np.ndarray:
    return img[y * T + T // 2, x * T + T // 2].astype(int)


def red_mask(img: np.ndarray) -> np.ndarray:
    """Pixels at least about half covered by the (antialiased) agent triangle."""
    r, g, b = (img[..., k].astype(int) for k in range(3))
    return (r > g + 80) & (r > b + 80)


def changed_tiles(a: np.ndarray, b: np.ndarray) -> set[tuple[int, int]]:
    ys, xs = np.nonzero((a != b).any(-1))
    return {(int(x) // T, int(y) // T) for x, y in zip(xs, ys, strict=True)}


def test_shape_dtype_and_colours(level):
    img = render_level(level, tile=T)
    assert img.shape == (7 * T, 7 * T, 3) and img.dtype == np.uint8
    r, g, b = centre(img, 5, 5)  # goal
    assert g > r + 60 and g > b + 60
    assert (centre(img, 2, 2) < 80).all()  # interior wall
    assert (centre(img, 0, 3) < 80).all()  # border wall
    assert (centre(img, 3, 1) > 200).all()  # empty
    # thin grid lines: an empty tile's corner pixel is darker than its centre
    assert (img[1 * T, 3 * T].astype(int) < centre(img, 3, 1) - 20).all()
    with pytest.raises(ValueError, match="render_levels"):
        render_level(torch.stack([level, level]), tile=T)


@pytest.mark.parametrize("d", range(4))
def test_agent_triangle_points_its_way(level, d):
    ax, ay = 3, 3
    img = render_level(level, tile=16, agent_pos=(ax, ay), agent_dir=d)
    red = red_mask(img)
    ys, xs = np.nonzero(red)
    assert len(xs) > 40
    # all red inside the agent's tile
    assert xs.min() >= ax * 16 and xs.max() < (ax + 1) * 16
    assert ys.min() >= ay * 16 and ys.max() < (ay + 1) * 16
    # the start cell (1, 1) has no agent any more
    assert not red[16:32, 16:32].any()
    dx, dy = DIRS[d]
    cx, cy = ax * 16 + 8, ay * 16 + 8
    along = (xs + 0.5 - cx) * dx + (ys + 0.5 - cy) * dy
    across = (xs + 0.5 - cx) * -dy + (ys + 0.5 - cy) * dx
    # the tip reaches far ahead of the centre, symmetric about the facing axis
    assert along.max() >= 4
    assert abs(across.mean()) < 0.5
    # a triangle narrows towards its tip: its front quarter holds far fewer pixels than its back
    lo, hi = along.min(), along.max()
    front = (along > lo + 0.75 * (hi - lo)).sum()
    back = (along < lo + 0.25 * (hi - lo)).sum()
    assert front * 3 < back
    # the front-most red pixels are on the axis, the back-most span most of the tile
    assert np.abs(across[along == hi]).max() < 2
    assert np.ptp(across[along == lo]) > 6


def test_default_agent_is_level_start(level):
    img = render_level(level, tile=16)
    ys, xs = np.nonzero(red_mask(img))
    assert len(xs) and set((xs // 16).tolist()) == {1} and set((ys // 16).tolist()) == {1}
    assert (render_level(level, tile=16) == render_level(level, tile=16, agent_pos=(1, 1), agent_dir=0)).all()


def expected_view(pos, d, v, h, w):
    """In-grid cells of the view square, from the brief's formula, written independently."""
    fx, fy = DIRS[d]
    rx, ry = DIRS[(d + 1) % 4]
    cells = set()
    for i in range(v):
        for j in range(v):
            ahead, right = v - 1 - j, i - v // 2
            x, y = pos[0] + fx * ahead + rx * right, pos[1] + fy * ahead + ry * right
            if 0 <= x < w and 0 <= y < h:
                cells.add((x, y))
    return cells


def test_view_formula_by_hand():
    # east from (2, 3), V=3: x 2..4, y 2..4; north from (4, 6), V=5: x 2..6, y 2..6
    assert expected_view((2, 3), 0, 3, 9, 9) == {(x, y) for x in range(2, 5) for y in range(2, 5)}
    assert expected_view((4, 6), 3, 5, 9, 9) == {(x, y) for x in range(2, 7) for y in range(2, 7)}


@pytest.mark.parametrize("d", range(4))
def test_view_cells_match_the_hand_written_view(d):
    # view_cells uses the env's geometry (level.view_offsets); expected_view is written out here
    cells = {tuple(c) for c in view_cells((4, 6), d, 5).tolist()}
    assert cells == expected_view((4, 6), d, 5, 99, 99)


@pytest.mark.parametrize("d", range(4))
@pytest.mark.parametrize("pos", [(2, 3), (4, 6), (6, 1)])
def test_view_shading_changes_exactly_the_view(d, pos):
    lvl = MazeLevel.empty(9)
    lvl.goal_pos[:] = torch.tensor([7, 7])
    plain = render_level(lvl, tile=T, agent_pos=pos, agent_dir=d)
    shaded = render_level(lvl, tile=T, agent_pos=pos, agent_dir=d, view_size=5)
    want = expected_view(pos, d, 5, 9, 9)
    assert len(want) >= 10  # some views are clipped by the grid edge, none vanish
    assert changed_tiles(plain, shaded) == want


def test_view_shading_on_walls_and_goal(level):
    # agent (4, 5) facing east sees the goal (5, 5) and the border; both are tinted
    plain = render_level(level, tile=T, agent_pos=(4, 5), agent_dir=0)
    shaded = render_level(level, tile=T, agent_pos=(4, 5), agent_dir=0, view_size=3)
    tiles = changed_tiles(plain, shaded)
    assert (5, 5) in tiles and (6, 5) in tiles and (4, 6) in tiles
    assert tiles == expected_view((4, 5), 0, 3, 7, 7)
    r, g, b = centre(shaded, 5, 5)
    assert g > r and g > b  # the goal stays green under the tint


def test_render_levels_batches(level):
    other = level.clone()
    other.agent_dir = torch.tensor(2)
    batch = torch.stack([level, other, level])
    imgs = render_levels(batch, tile=T)
    assert imgs.shape == (3, 7 * T, 7 * T, 3) and imgs.dtype == np.uint8
    for b in range(3):
        assert (imgs[b] == render_level(batch[b], tile=T)).all()
    assert not (imgs[0] == imgs[1]).all()
    pos = torch.tensor([[3, 3], [3, 1], [1, 3]])
    moved = render_levels(batch, tile=T, agent_pos=pos, agent_dir=torch.tensor([0, 1, 2]), view_size=3)
    assert (moved[1] == render_level(batch[1], tile=T, agent_pos=(3, 1), agent_dir=1, view_size=3)).all()


def test_level_grid_different_sizes():
    a = np.full((10, 20, 3), 7, np.uint8)
    b = np.full((30, 15, 3), 9, np.uint8)
    c = np.full((5, 5, 3), 11, np.uint8)
    grid = level_grid([a, b, c], ncols=2, pad=2)
    # cells are 30 x 20; two columns, two rows
    assert grid.shape == (2 * (30 + 2) + 2, 2 * (20 + 2) + 2, 3)
    assert (grid[12:22, 2:22] == 7).all()  # a centred vertically in cell (0, 0)
    assert (grid[2:32, 24 + 2 : 24 + 17] == 9).all()  # b centred horizontally in cell (0, 1)
    y0, x0 = 2 + 32 + 12, 2 + 7  # c centred in cell (1, 0)
    assert (grid[y0 : y0 + 5, x0 : x0 + 5] == 11).all()
    assert (grid[:2] == 255).all() and (grid[:, :2] == 255).all()
    assert (grid == 7).sum() == a.size and (grid == 11).sum() == c.size
    assert level_grid([a], ncols=4, background=(0, 0, 0)).shape == (18, 28, 3)


def test_save_level_grid_png(tmp_path, level):
    levels = [level, MazeLevel.empty(9)]  # different sizes: a list, not a stacked batch
    plain = save_level_grid(levels, tmp_path / "plain.png", ncols=2, tile=T)
    img = iio.imread(plain)
    expect = level_grid([render_level(lv, tile=T) for lv in levels], 2)
    assert img.shape == expect.shape and (img[..., :3] == expect).all()

    titled = save_level_grid([level, MazeLevel.empty(9)], tmp_path / "titled.png", ncols=2,
                             titles=["seven", "nine"], tile=T)
    img = iio.imread(titled)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 200
    rgb = img[..., :3].astype(int)
    green = (rgb[..., 1] > rgb[..., 0] + 60) & (rgb[..., 1] > rgb[..., 2] + 60)
    assert green.any() and red_mask(img[..., :3]).any()
    batch = torch.stack([level, level])  # a stacked batch works too
    img = iio.imread(save_level_grid(batch, tmp_path / "batch.png", ncols=1, tile=T))
    assert img.shape[:2] == (2 * (7 * T + 4) + 4, 7 * T + 8)
    with pytest.raises(ValueError, match="titles"):
        save_level_grid([level], tmp_path / "x.png", titles=["a", "b"])


def make_env(level: MazeLevel, n: int = 2) -> MazeEnv:
    env = MazeEnv(n, size=level.grid_shape[0], seed=0)
    env.reset(levels=torch.stack([level] * n))
    return env


def test_render_episode_random(level):
    env = make_env(level)
    frames = render_episode(env, tile=T, max_steps=5, slot=1)
    assert len(frames) == 6  # the goal is 8 moves away: the cap ends it
    assert (frames[0] == render_level(level, tile=T, view_size=env.view_size)).all()
    assert all(f.shape == frames[0].shape and f.dtype == np.uint8 for f in frames)
    again = render_episode(env, tile=T, max_steps=5, slot=1)
    assert all((a == b).all() for a, b in zip(frames, again, strict=True))  # seeded


def test_render_episode_scripted_turn_and_done(level):
    env = make_env(level)
    calls = []

    def policy(td):
        td["action"] = torch.full((env.num_envs,), 1 if not calls else 2)  # right, then forward
        calls.append(1)
        return td

    frames = render_episode(env, policy, tile=T, max_steps=3)
    assert len(frames) == 4
    assert (frames[0] == render_level(level, tile=T, view_size=5)).all()
    assert (frames[1] == render_level(level, tile=T, agent_dir=1, view_size=5)).all()
    assert (frames[2] == render_level(level, tile=T, agent_pos=(1, 2), agent_dir=1, view_size=5)).all()

    # one step from the goal, forward ends the episode after one step
    near = level.clone()
    near.agent_pos = torch.tensor([4, 5])
    env = make_env(near)
    frames = render_episode(env, lambda td: td.set("action", torch.full((2,), 2)), tile=T)
    assert len(frames) == 2
    assert (frames[1] == render_level(near, tile=T, agent_pos=(5, 5), agent_dir=0, view_size=5)).all()


def test_save_gif(tmp_path, level):
    frames = [render_level(level, tile=T, agent_pos=(1 + k, 3), agent_dir=k % 4) for k in range(5)]
    path = save_gif(frames, tmp_path / "ep.gif", fps=10)
    back = iio.imread(path, index=None)
    assert back.shape[:3] == (5, 7 * T, 7 * T)
    assert np.abs(back[2][..., :3].astype(int) - frames[2]).max() <= 8
    with pytest.raises(ValueError):
        save_gif([], tmp_path / "none.gif")


def test_cli(tmp_path):
    pytest.importorskip("traced_rl.envs.maze.suite")
    from traced_rl.envs.maze.render import main

    out = tmp_path / "levels.png"
    gif = tmp_path / "ep.gif"
    assert main(["--suite", "minigrid", "--out", str(out), "--tile", "6",
                 "--gif", str(gif), "--gif-steps", "10"]) == 0
    assert out.exists() and out.stat().st_size > 0
    assert iio.imread(out).ndim == 3
    assert gif.exists() and 1 <= iio.imread(gif, index=None).shape[0] <= 11


def extent(mask: np.ndarray) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)`` pixel bounds (inclusive) of a non-empty mask."""
    ys, xs = np.nonzero(mask)
    assert len(xs), "nothing of that colour in the picture"
    return int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())


@pytest.mark.parametrize("size", [15, 21, 51, 101])
def test_markers_are_no_specks_on_big_mazes(size):
    """Goal and agent fill one cell up to 25 cells a side and 1/25 of the picture's side from
    there on: on PerfectMazeLarge / XL sizes they take the same share of the picture (and the
    triangle the same fraction of its square) as the cell-sized markers of a 25x25 maze."""
    from traced_rl.envs.maze.render import MARKER_FRACTION, marker_size

    tile = 8
    level = MazeLevel.empty(size)
    ax, ay = size // 2, size // 3
    img = render_level(level, tile=tile, agent_pos=(ax, ay), agent_dir=0)
    side = size * tile
    marker = tile if size <= 25 else MARKER_FRACTION * side  # pixels: a cell, or 1/25 of the picture
    n = marker_size(size, size, tile)
    assert n == pytest.approx(marker, abs=0.5)

    r, g, b = (img[..., k].astype(int) for k in range(3))
    gx0, gy0, gx1, gy1 = extent((g > r + 60) & (g > b + 60))  # the goal's green (grid lines included)
    assert gx1 - gx0 + 1 == gy1 - gy0 + 1 == n
    gx, gy = size - 2, size - 2  # the goal cell, next to the border: the square stays in the picture
    assert gx0 <= gx * tile and gx1 >= (gx + 1) * tile - 1 and gy0 <= gy * tile and gy1 >= (gy + 1) * tile - 1
    assert gx1 < side and gy1 < side

    x0, y0, x1, y1 = extent(red_mask(img))
    width, height = x1 - x0 + 1, y1 - y0 + 1
    # the east-facing triangle spans 0.76 of its square's width and 0.62 of its height
    # (pixels at least half covered: the thin tip loses a pixel or two)
    assert width == pytest.approx(0.76 * n, abs=2) and height == pytest.approx(0.62 * n, abs=2)
    cx, cy = (ax + 0.5) * tile, (ay + 0.5) * tile  # centred on the agent's cell
    assert (x0 + x1 + 1) / 2 == pytest.approx(cx, abs=1.5) and (y0 + y1 + 1) / 2 == pytest.approx(cy, abs=1.5)
    if size > 25:
        assert width / side == pytest.approx(0.76 * MARKER_FRACTION, abs=2.5 / side)  # not a speck


def test_big_maze_markers_at_the_border_stay_in_the_picture():
    """An agent in the corner cell of a 101x101 maze: its triangle is cut by nothing and still
    covers its cell; facing north it points up."""
    from traced_rl.envs.maze.render import marker_size

    tile, size = 8, 101
    img = render_level(MazeLevel.empty(size), tile=tile, agent_pos=(1, 1), agent_dir=3)
    n = marker_size(size, size, tile)
    assert n > 3 * tile
    x0, y0, x1, y1 = extent(red_mask(img))
    assert x0 >= 0 and y0 >= 0 and x1 < n and y1 < n  # shifted inwards, inside the picture
    assert x0 <= tile and x1 >= 2 * tile - 1 and y0 <= tile and y1 >= 2 * tile - 1  # over cell (1, 1)
    assert x1 - x0 + 1 == pytest.approx(0.62 * n, abs=1.5) and y1 - y0 + 1 == pytest.approx(0.76 * n, abs=1.5)
    tip_row = red_mask(img)[y0]
    assert abs(np.nonzero(tip_row)[0].mean() - (x0 + x1) / 2) <= 1.5  # the tip is the top middle
