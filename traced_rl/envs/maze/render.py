"""Pictures of maze levels and episodes: RGB arrays, level grids (PNG) and GIFs.

Everything is drawn with numpy on the cell grid and then blown up to pixels, so a
101x101 maze renders in milliseconds. Colours: walls dark grey, empty cells light
grey with thin grid lines, the goal green, the agent a red triangle pointing where
it faces, and (optionally) the agent's egocentric ``view_size`` square tinted yellow.

Marker size: the goal fills a square and the agent's triangle most of it; the square is
one cell, or :data:`MARKER_FRACTION` of the picture's longer side where that is more, so
that on a big maze (PerfectMazeLarge, 51x51: 2 cells; PerfectMazeXL, 101x101: 4 cells)
the markers are not specks: they are the same share of the picture, whatever its size,
once a maze has more than 25 cells a side. A marker wider than a cell is centred on
its cell (shifted inwards at the picture's edges, still covering the cell) and drawn over
the walls and tints around it.

Files go through ``imageio``; titled grids through ``matplotlib``. Both belong to the
``viz`` extra (``pip install -e ".[viz]"``, also in ``dev``) and are imported lazily, so
this module imports without them.

CLI, one level of every maze of a held-out suite in one PNG (and a random-policy GIF)::

    python -m traced_rl.envs.maze.render --suite minigrid --out levels.png \\
        [--tile 16] [--ncols 4] [--seed 0] [--gif ep.gif --maze Labyrinth --gif-steps 100]
"""

from __future__ import annotations

import argparse
import functools
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tensordict import TensorDictBase

from traced_rl.envs.maze.level import MazeLevel, view_offsets

if TYPE_CHECKING:
    from traced_rl.envs.maze.env import MazeEnv

__all__ = [
    "render_level",
    "render_levels",
    "view_cells",
    "level_grid",
    "save_level_grid",
    "render_episode",
    "save_gif",
    "main",
]

WALL_RGB = np.array([48, 48, 48], dtype=np.float32)
EMPTY_RGB = np.array([232, 232, 232], dtype=np.float32)
GOAL_RGB = np.array([40, 170, 60], dtype=np.float32)
AGENT_RGB = np.array([220, 30, 30], dtype=np.float32)
VIEW_RGB = np.array([255, 215, 40], dtype=np.float32)
VIEW_ALPHA = 0.35
GRID_LINE_SHADE = 0.82  # grid-line pixels are their tile's colour times this
#: the goal / agent marker's side is at least this fraction of the picture's longer side
MARKER_FRACTION = 1 / 25


_EXTRA_HINT = "install the 'viz' extra: pip install -e \".[viz]\" (or the 'dev' extra)"


def _imageio():
    """``imageio.v3``, or an ImportError that says which extra to install."""
    try:
        import imageio.v3 as iio
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError(f"traced_rl.envs.maze.render needs imageio to write files; {_EXTRA_HINT}") from err
    return iio


# ---------------------------------------------------------------------- single levels
@functools.lru_cache(maxsize=64)
def _triangle_coverage(tile: int, direction: int, supersample: int = 4) -> np.ndarray:
    """Fraction of each pixel covered by the agent triangle, ``float32[tile, tile]`` (read-only).

    The east-facing triangle (MiniGrid's shape, tip at the middle of the right edge) is
    rotated by ``direction`` quarter turns clockwise on screen (y points down). Every
    sub-pixel centre of a ``supersample``-times finer grid is tested against the three
    edges at once; averaging the sub-pixels antialiases the edges, which on 16-pixel
    tiles otherwise look like a staircase.
    """
    east = np.array([[0.88, 0.50], [0.12, 0.19], [0.12, 0.81]])  # (u, v) in tile units
    rel = east - 0.5
    for _ in range(direction % 4):
        rel = np.stack([-rel[:, 1], rel[:, 0]], axis=1)  # (x, y) -> (-y, x): +90 deg on screen
    verts = rel + 0.5
    n = tile * supersample
    c = (np.arange(n) + 0.5) / n
    u, v = np.meshgrid(c, c, indexing="xy")  # u: column (x), v: row (y), both [n, n]

    def edge(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        # sign of the cross product (b - a) x (p - a) for every sub-pixel p
        return (b[0] - a[0]) * (v - a[1]) - (b[1] - a[1]) * (u - a[0])

    e0, e1, e2 = edge(verts[0], verts[1]), edge(verts[1], verts[2]), edge(verts[2], verts[0])
    inside = ((e0 >= 0) & (e1 >= 0) & (e2 >= 0)) | ((e0 <= 0) & (e1 <= 0) & (e2 <= 0))
    cover = inside.reshape(tile, supersample, tile, supersample).mean(axis=(1, 3), dtype=np.float32)
    cover.setflags(write=False)
    return cover


def marker_size(height: int, width: int, tile: int) -> int:
    """Side in pixels of the square the goal fills (and the agent's triangle is drawn in) on
    a ``height x width``-cell maze drawn with ``tile``-pixel cells: one cell, or
    :data:`MARKER_FRACTION` of the picture's longer side where that is more."""
    return max(tile, round(MARKER_FRACTION * max(height, width) * tile))


def _marker_start(cell: int, tile: int, size: int, limit: int) -> int:
    """First pixel (row or column) of a ``size``-pixel marker centred on ``cell``, shifted to
    lie inside ``[0, limit)``; ``cell * tile`` for a one-cell marker."""
    start = (2 * cell + 1) * tile // 2 - size // 2 if size > tile else cell * tile
    return min(max(start, 0), max(limit - size, 0))


def view_cells(agent_pos: Sequence[int], agent_dir: int, view_size: int) -> np.ndarray:
    """World cells ``(x, y)`` of the agent's egocentric view, ``int64[V * V, 2]``.

    View cell ``(i, j)`` lies ``V - 1 - j`` cells ahead and ``i - V // 2`` cells to the
    right of the agent (the right of direction ``d`` is ``(d + 1) % 4``), as in
    :class:`~traced_rl.envs.maze.env.MazeEnv`'s observation. Cells may fall outside the grid.
    """
    off = view_offsets(view_size)[int(agent_dir) % 4].numpy()  # [V, V, 2], the env's geometry
    return (np.asarray(agent_pos, dtype=np.int64) + off).reshape(-1, 2)


def _as_xy(value: Any) -> tuple[int, int]:
    arr = value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else np.asarray(value)
    arr = arr.reshape(-1)
    if arr.shape != (2,):
        raise ValueError(f"agent_pos must be one (x, y) pair, got shape {tuple(arr.shape)}")
    return int(arr[0]), int(arr[1])


def render_level(
    level: MazeLevel,
    *,
    tile: int = 16,
    agent_pos: Any = None,
    agent_dir: Any = None,
    view_size: int | None = None,
) -> np.ndarray:
    """Draw one (unbatched) level, ``uint8[H * tile, W * tile, 3]``.

    Args:
        level: a ``MazeLevel`` with empty batch shape.
        tile: pixels per cell side.
        agent_pos: ``(x, y)`` to draw the agent at; default the level's start cell.
        agent_dir: direction 0..3 to draw the agent facing; default the level's start direction.
        view_size: if given, tint the ``V x V`` cells the agent sees (in-grid ones only).

    On mazes of more than 25 cells a side the goal and the agent are drawn larger than a cell
    (:func:`marker_size`, module docstring).
    """
    if level.batch_dims != 0:
        raise ValueError(
            f"render_level takes one level, got batch shape {tuple(level.batch_size)}; use render_levels"
        )
    if tile < 1:
        raise ValueError(f"tile must be >= 1, got {tile}")
    walls = level.walls.detach().cpu().numpy().astype(bool)  # [H, W]
    h, w = walls.shape
    ax, ay = _as_xy(level.agent_pos if agent_pos is None else agent_pos)
    adir = int(level.agent_dir if agent_dir is None else torch.as_tensor(agent_dir).reshape(()))
    gx, gy = _as_xy(level.goal_pos)

    size = marker_size(h, w, tile)
    cells = np.where(walls[..., None], WALL_RGB, EMPTY_RGB)  # [H, W, 3] float
    if size == tile:
        cells[gy, gx] = GOAL_RGB
    img = np.repeat(np.repeat(cells, tile, axis=0), tile, axis=1)  # [H*t, W*t, 3]

    if tile >= 4:  # grid lines on each tile's top/left edge, plus the picture's far edges
        img[::tile] *= GRID_LINE_SHADE
        img[:, ::tile] *= GRID_LINE_SHADE
        img[-1] *= GRID_LINE_SHADE
        img[:, -1] *= GRID_LINE_SHADE

    if view_size is not None:
        seen = view_cells((ax, ay), adir, view_size)
        ok = (seen[:, 0] >= 0) & (seen[:, 0] < w) & (seen[:, 1] >= 0) & (seen[:, 1] < h)
        mask = np.zeros((h, w), dtype=bool)
        mask[seen[ok, 1], seen[ok, 0]] = True
        pix = np.repeat(np.repeat(mask, tile, axis=0), tile, axis=1)
        img[pix] = (1.0 - VIEW_ALPHA) * img[pix] + VIEW_ALPHA * VIEW_RGB

    if size > tile:  # a big maze: the goal square goes over the cells around it
        y0, x0 = _marker_start(gy, tile, size, img.shape[0]), _marker_start(gx, tile, size, img.shape[1])
        img[y0 : y0 + size, x0 : x0 + size] = GOAL_RGB
    if 0 <= ax < w and 0 <= ay < h:  # the triangle goes on top of every tint
        y0, x0 = _marker_start(ay, tile, size, img.shape[0]), _marker_start(ax, tile, size, img.shape[1])
        block = img[y0 : y0 + size, x0 : x0 + size]
        cover = _triangle_coverage(size, adir % 4)[: block.shape[0], : block.shape[1], None]
        block[:] = (1.0 - cover) * block + cover * AGENT_RGB
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def render_levels(levels: MazeLevel, **kw: Any) -> np.ndarray:
    """Draw a 1-D batch of levels, ``uint8[B, H * tile, W * tile, 3]``.

    Keyword arguments are those of :func:`render_level`; ``agent_pos`` (``[B, 2]``) and
    ``agent_dir`` (``[B]``), if given, are per level.
    """
    if levels.batch_dims != 1:
        raise ValueError(f"render_levels takes a 1-D batch, got batch shape {tuple(levels.batch_size)}")
    pos, dirs = kw.pop("agent_pos", None), kw.pop("agent_dir", None)
    frames = [
        render_level(
            levels[b],
            agent_pos=None if pos is None else pos[b],
            agent_dir=None if dirs is None else dirs[b],
            **kw,
        )
        for b in range(levels.shape[0])
    ]
    if not frames:
        raise ValueError("render_levels got an empty batch")
    return np.stack(frames)


# ---------------------------------------------------------------------- grids and files
def _rgb(image: np.ndarray) -> np.ndarray:
    """``uint8[h, w, 3]`` from a grey ``[h, w]``, RGB or RGBA image."""
    image = np.asarray(image)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
    if image.ndim != 3 or image.shape[-1] not in (3, 4):
        raise ValueError(f"expected an [h, w, 3] image, got shape {image.shape}")
    return image[..., :3].astype(np.uint8, copy=False)


def level_grid(
    images: Sequence[np.ndarray], ncols: int, pad: int = 4, background: int | Sequence[int] = 255
) -> np.ndarray:
    """Tile images (sizes may differ) row by row into one picture, ``uint8[Hg, Wg, 3]``.

    Every cell is as large as the largest image; each image is centred in its cell, and
    ``pad`` background pixels separate cells and frame the whole grid.
    """
    imgs = [_rgb(im) for im in images]
    if not imgs:
        raise ValueError("level_grid got no images")
    ncols = max(1, min(ncols, len(imgs)))
    nrows = math.ceil(len(imgs) / ncols)
    ch = max(im.shape[0] for im in imgs)
    cw = max(im.shape[1] for im in imgs)
    canvas = np.empty((nrows * (ch + pad) + pad, ncols * (cw + pad) + pad, 3), dtype=np.uint8)
    canvas[:] = np.asarray(background, dtype=np.uint8)
    for k, im in enumerate(imgs):
        r, c = divmod(k, ncols)
        y = pad + r * (ch + pad) + (ch - im.shape[0]) // 2
        x = pad + c * (cw + pad) + (cw - im.shape[1]) // 2
        canvas[y : y + im.shape[0], x : x + im.shape[1]] = im
    return canvas


def _to_images(levels_or_images: Any, tile: int) -> list[np.ndarray]:
    """Render ``MazeLevel`` (batched or not) / lists of levels; pass images through."""
    if isinstance(levels_or_images, MazeLevel):
        if levels_or_images.batch_dims == 0:
            return [render_level(levels_or_images, tile=tile)]
        return list(render_levels(levels_or_images, tile=tile))
    return [render_level(x, tile=tile) if isinstance(x, MazeLevel) else _rgb(x) for x in levels_or_images]


def save_level_grid(
    levels_or_images: Any,
    path: str | Path,
    *,
    ncols: int = 4,
    titles: list[str] | None = None,
    tile: int = 16,
) -> Path:
    """Write levels (a ``MazeLevel`` batch, a list of levels, or RGB images) as one PNG.

    Without ``titles`` the pixels of :func:`level_grid` are written as they are (imageio).
    With ``titles`` (one per image) matplotlib draws one titled subplot per image, without
    ticks; small mazes are scaled up to the common cell size.

    Returns:
        The path written.
    """
    images = _to_images(levels_or_images, tile)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if titles is None:
        _imageio().imwrite(path, level_grid(images, ncols), extension=".png")
        return path
    if len(titles) != len(images):
        raise ValueError(f"got {len(titles)} titles for {len(images)} images")
    try:
        from matplotlib.figure import Figure  # no pyplot: no global state, no GUI backend
    except ImportError as err:
        raise ImportError(f"save_level_grid(titles=...) needs matplotlib; {_EXTRA_HINT}") from err
    ncols = max(1, min(ncols, len(images)))
    nrows = math.ceil(len(images) / ncols)
    dpi = 100
    # each cell shows the largest image at about its own pixel size, and no smaller than
    # 2.4 inches so that a title of 11 pt or more fits above even a 9x9 maze
    side = max(2.4, max(max(im.shape[:2]) for im in images) / dpi)
    fontsize = max(11.0, 1.6 * side)  # big pictures get big titles, still legible once shrunk
    fig = Figure(figsize=(ncols * side, nrows * (side + 0.35)), dpi=dpi, layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False)
    for k, ax in enumerate(axes.flat):
        ax.set_axis_off()
        if k < len(images):
            ax.imshow(images[k], interpolation="nearest")
            ax.set_title(titles[k], fontsize=fontsize)
    fig.savefig(path, format="png", dpi=dpi, facecolor="white")
    return path


# ---------------------------------------------------------------------- episodes
def render_episode(
    env: MazeEnv,
    policy: Callable[[TensorDictBase], TensorDictBase] | None = None,
    *,
    slot: int = 0,
    max_steps: int | None = None,
    tile: int = 16,
    seed: int = 0,
    with_return: bool = False,
) -> list[np.ndarray] | tuple[list[np.ndarray], float]:
    """Play one episode in slot ``slot`` of ``env`` and draw every state.

    The env is reset (``env.reset()``, which restarts the loaded levels) and stepped with
    ``env.step`` / ``step_mdp`` until the slot's ``("next", "done")`` is set or
    ``max_steps`` steps (default ``env.max_steps``) are taken. All slots step; only
    ``slot`` is drawn, with its view square tinted. ``env`` may be a ``TransformedEnv`` of a
    ``MazeEnv`` (e.g. with the primer a recurrent policy needs).

    Args:
        policy: ``TensorDict -> TensorDict`` writing ``"action"`` (TorchRL style); ``None``
            draws uniform actions among left/right/forward from a generator seeded with ``seed``.
        with_return: also return the slot's summed reward.

    Returns:
        Frames ``uint8[H * tile, W * tile, 3]``, the start state first (``steps + 1`` frames)
        (and the return, with ``with_return``).
    """
    from torchrl.envs.utils import step_mdp  # torchrl is heavy; only episodes need it

    maze = getattr(env, "base_env", env)
    if not 0 <= slot < maze.num_envs:
        raise ValueError(f"slot {slot} is out of range for an env with {maze.num_envs} slots")
    max_steps = maze.max_steps if max_steps is None else max_steps
    gen = torch.Generator().manual_seed(seed)
    level = maze.levels[slot]

    def frame() -> np.ndarray:
        return render_level(
            level, tile=tile, agent_pos=maze.agent_pos[slot], agent_dir=maze.agent_dir[slot],
            view_size=maze.view_size,
        )

    ret = 0.0
    with torch.no_grad():
        td = env.reset()
        frames = [frame()]
        for _ in range(max_steps):
            if policy is None:
                td["action"] = torch.randint(0, 3, (maze.num_envs,), generator=gen).to(maze.device)
            else:
                out = policy(td)
                td = td if out is None else out  # in-place TensorDictModules may return None
            td = env.step(td)
            frames.append(frame())
            ret += float(td["next", "reward"][slot].sum())
            if bool(td["next", "done"][slot].any()):
                break
            td = step_mdp(td)
    return (frames, ret) if with_return else frames


def save_gif(frames: Sequence[np.ndarray], path: str | Path, fps: float = 8) -> Path:
    """Write frames (``uint8[h, w, 3]`` each, same size) as a GIF that loops forever.

    Pillow merges *identical consecutive* frames into one longer frame (timing is kept),
    so the file may hold fewer frames than given when the agent bumps into a wall.
    """
    if not frames:
        raise ValueError("save_gif got no frames")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    stack = np.stack([_rgb(f) for f in frames])
    _imageio().imwrite(path, stack, extension=".gif", duration=1000.0 / fps, loop=0)
    return path


# ---------------------------------------------------------------------- CLI
def main(argv: Sequence[str] | None = None) -> int:
    """Draw one level of every maze of a held-out suite into a PNG (and optionally a GIF)."""
    from traced_rl.envs.maze.suite import SUITES, load_suite  # written alongside; import late

    parser = argparse.ArgumentParser(
        prog="python -m traced_rl.envs.maze.render",
        description="Draw the held-out mazes of a suite (one level each, titled) into one PNG.",
    )
    parser.add_argument("--suite", choices=SUITES, default="minigrid")
    parser.add_argument("--out", required=True, help="PNG path of the level grid")
    parser.add_argument("--tile", type=int, default=16, help="pixels per cell (default 16)")
    parser.add_argument("--ncols", type=int, default=4, help="mazes per row (default 4)")
    parser.add_argument("--seed", type=int, default=0, help="level seed and random-policy seed")
    parser.add_argument("--gif", default=None, help="also write a random-policy episode GIF here")
    parser.add_argument("--maze", default=None, help="maze of the GIF (default: the suite's first)")
    parser.add_argument("--gif-steps", type=int, default=100, help="step cap of the GIF (default 100)")
    parser.add_argument("--fps", type=float, default=8, help="GIF frames per second (default 8)")
    args = parser.parse_args(argv)

    suite = load_suite(args.suite)
    names = list(suite)
    levels = [suite[n].levels(1, args.seed)[0] for n in names]
    out = save_level_grid(levels, args.out, ncols=args.ncols, titles=names, tile=args.tile)
    print(f"wrote {out} ({len(names)} mazes of suite {args.suite!r})")

    if args.gif is not None:
        name = args.maze or names[0]
        if name not in suite:
            parser.error(f"--maze {name!r} is not in suite {args.suite!r}; choose from {names}")
        entry = suite[name]
        env = entry.make_env(1, seed=args.seed)
        env.reset(levels=entry.levels(1, args.seed))  # the same level as in the PNG
        frames = render_episode(env, None, max_steps=args.gif_steps, tile=args.tile, seed=args.seed)
        save_gif(frames, args.gif, fps=args.fps)
        print(f"wrote {args.gif} ({len(frames)} frames of {name})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
