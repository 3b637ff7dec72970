"""One entry point for every held-out evaluation suite, maze and BipedalWalker.

``load_suite(name)`` forwards to the domain that owns ``name``: ``"minigrid"`` and
``"perfect_maze"`` to :func:`traced_rl.envs.maze.suite.load_suite`, ``"bipedal"`` to
:func:`traced_rl.envs.bipedal.suite.load_suite`. The domains' own functions stay as they
are; this only saves callers from knowing which domain a suite name belongs to. The
BipedalWalker domain is imported on first use: it needs Box2D, the mazes do not.
"""

from __future__ import annotations

from traced_rl.envs.maze import suite as _maze

__all__ = ["SUITES", "load_suite", "suite_subset"]

_BIPEDAL_SUITES: tuple[str, ...] = ("bipedal",)  # traced_rl.envs.bipedal.suite.SUITES
SUITES: tuple[str, ...] = (*_maze.SUITES, *_BIPEDAL_SUITES)


def load_suite(name: str) -> dict:
    """The named suite as an ordered ``{name: entry}``: ``HeldOutMaze`` or ``HeldOutTerrain`` entries."""
    if name in _maze.SUITES:
        return _maze.load_suite(name)
    if name in _BIPEDAL_SUITES:
        from traced_rl.envs.bipedal.suite import load_suite as load_bipedal

        return load_bipedal(name)
    raise ValueError(f"unknown suite {name!r}; valid suites: {', '.join(SUITES)}")


def suite_subset(name: str, only: list[str] | None, *, key: str) -> dict:
    """``load_suite(name)``, restricted to the entries ``only`` names (in that order) when it is
    not ``None``; a ``ValueError`` naming ``key`` (the config key or flag that gave ``only``)
    for an empty list or names the suite does not have."""
    suite = load_suite(name)
    if only is None:
        return suite
    unknown = [n for n in only if n not in suite]
    if unknown or not only:
        got = f"unknown names {unknown}" if unknown else "an empty list"
        raise ValueError(f"{key} must be a non-empty list of names from {list(suite)}; got {got}")
    return {n: suite[n] for n in only}
