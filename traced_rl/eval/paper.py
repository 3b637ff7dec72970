"""The TRACED paper's published numbers (ICLR 2026, appendix tables), to put beside ours.

    paper_cells("minigrid", "solved", 10000, "traced")   # [(PaperTable, {env | "mean": (mean, s.e.)})]

Each :class:`PaperTable` is one table of the paper as printed: mean ± s.e. over the paper's
seeds for every env of one of our suites, and the paper's "Mean" row. Env names are ours
(the paper's 16Rooms is ``SixteenRooms``, PerfectMaze(M) ``PerfectMazeMedium``, Basic
``BipedalWalker-v3``, Hardcore ``BipedalWalkerHardcore-v3``); algorithm names are our
``ALGORITHMS`` keys (TRACED − ATPL is ``traced_no_atpl``, TRACED − CL ``accel_atpl``; ADD,
which we do not implement, is ``add``). A value the paper prints without a standard error
(its ACCEL-CENIE means, which it estimates from CENIE's paper) has ``nan``.

These are facts from the paper's text, checked against it by ``tests/test_paper.py`` (every
"Mean" row agrees with the mean of its envs to the paper's rounding, but for one the paper
itself gets wrong, marked where it is).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["PaperTable", "PAPER_TABLES", "paper_cells"]

Cell = tuple[float, float]  # (mean, s.e.)

_MINIGRID = ("SixteenRooms", "SixteenRooms2", "SimpleCrossing", "FourRooms", "SmallCorridor", "LargeCorridor",
             "Labyrinth", "Labyrinth2", "Maze", "Maze2", "Maze3", "PerfectMazeMedium")
_PERFECT = ("PerfectMazeLarge", "PerfectMazeXL")
_BIPEDAL = ("BipedalWalker-v3", "BipedalWalkerHardcore-v3", "Stairs", "PitGap", "Stump", "Roughness")
_NAN = float("nan")


@dataclass(frozen=True)
class PaperTable:
    """One of the paper's result tables.

    ``cells[(algo, updates)]`` is ``{env: (mean, s.e.)}`` over ``envs``, plus ``"mean"``
    when the paper prints a Mean row. ``workers`` is the number of parallel PPO envs
    (the recipes' ``collector.num_envs``); ``seeds`` is ``None`` where the paper does not
    say.
    """

    key: str
    title: str
    suite: str
    value: str  # "solved" or "return": the column of python -m traced_rl.eval it compares with
    workers: int
    seeds: int | None
    envs: tuple[str, ...]
    cells: dict[tuple[str, int], dict[str, Cell]]

    def describe(self) -> str:
        seeds = f"{self.seeds} seeds" if self.seeds else "seeds not stated"
        return f"{self.title} ({self.workers} workers, {seeds})"


def _table(key: str, title: str, suite: str, value: str, workers: int, seeds: int | None,
           envs: tuple[str, ...], rows: dict[tuple[str, int], tuple]) -> PaperTable:
    """``rows[(algo, updates)]``: one (mean, s.e.) per env, then the Mean row's (mean, s.e.) if printed."""
    cells = {}
    for k, row in rows.items():
        if len(row) not in (len(envs), len(envs) + 1):
            raise ValueError(f"paper table {key} {k}: {len(row)} values for {len(envs)} envs")
        cells[k] = dict(zip((*envs, "mean")[:len(row)], row, strict=True))
    return PaperTable(key, title, suite, value, workers, seeds, envs, cells)


PAPER_TABLES: dict[str, PaperTable] = {t.key: t for t in (
    _table("minigrid", "Table tab:minigrid_performance, MiniGrid zero-shot solved rates", "minigrid", "solved", 16, 10,
           _MINIGRID, {
               ("dr", 10000): ((.40, .12), (.10, .09), (.58, .05), (.32, .04), (.30, .07), (.36, .13), (.10, .10),
                               (.10, .10), (.02, .01), (.19, .12), (.27, .13), (.06, .02), (.23, .05)),
               ("plr", 10000): ((.81, .06), (.42, .11), (.72, .03), (.47, .01), (.52, .13), (.33, .13), (.50, .15),
                                (.28, .13), (.13, .10), (.43, .14), (.57, .13), (.24, .05), (.45, .04)),
               ("add", 10000): ((.72, .10), (.14, .05), (.63, .03), (.39, .03), (.47, .10), (.35, .09), (.22, .13),
                                (.00, .00), (.04, .02), (.09, .08), (.20, .10), (.17, .08), (.28, .04)),
               ("accel", 10000): ((.76, .12), (.48, .13), (.81, .03), (.46, .02), (.37, .14), (.44, .15), (.60, .15),
                                  (.52, .14), (.41, .13), (.44, .15), (.78, .13), (.41, .05), (.54, .03)),
               ("traced", 10000): ((.53, .14), (.58, .13), (.85, .03), (.46, .02), (.49, .13), (.43, .11), (.93, .03),
                                   (.96, .03), (.70, .10), (.60, .10), (.81, .06), (.64, .07), (.66, .03)),
               ("dr", 20000): ((.51, .13), (.27, .11), (.73, .02), (.50, .02), (.74, .10), (.54, .13), (.58, .16),
                               (.18, .12), (.10, .10), (.16, .11), (.46, .14), (.20, .05), (.41, .03)),
               ("plr", 20000): ((.86, .06), (.55, .15), (.80, .03), (.53, .03), (.61, .11), (.32, .11), (.92, .06),
                                (.64, .15), (.52, .16), (.56, .14), (.95, .04), (.55, .08), (.65, .04)),
               ("add", 20000): ((.64, .12), (.18, .10), (.74, .04), (.61, .03), (.74, .04), (.72, .06), (.90, .10),
                                (.63, .14), (.20, .13), (.28, .10), (.54, .16), (.36, .08), (.55, .04)),
               ("accel", 20000): ((.65, .10), (.58, .14), (.85, .02), (.49, .03), (.22, .13), (.25, .12), (.80, .13),
                                  (.78, .13), (.59, .14), (.65, .13), (.86, .09), (.53, .08), (.60, .05)),
           }),
    _table("minigrid_ablation", "Table tab:minigrid_ablation, MiniGrid ablations", "minigrid", "solved", 16, 10,
           _MINIGRID, {
               ("accel", 10000): ((.70, .19), (.44, .17), (.77, .02), (.46, .04), (.03, .03), (.11, .10), (.55, .23),
                                  (.88, .10), (.42, .24), (.42, .24), (.80, .20), (.33, .04), (.49, .04)),
               ("traced_no_atpl", 10000): ((.72, .14), (.01, .01), (.68, .04), (.36, .02), (.44, .21), (.42, .22),
                                           (.40, .24), (.16, .11), (.29, .19), (.30, .19), (.68, .20), (.34, .02),
                                           (.40, .04)),
               ("accel_atpl", 10000): ((.91, .06), (.79, .17), (.86, .04), (.48, .04), (.57, .20), (.65, .21),
                                       (.49, .20), (.62, .18), (.63, .20), (.41, .15), (.86, .12), (.53, .07),
                                       (.65, .03)),
               ("traced", 10000): ((.79, .19), (.72, .17), (.89, .01), (.47, .02), (.49, .17), (.50, .14), (1.0, .00),
                                   (.98, .01), (.59, .17), (.42, .19), (.86, .07), (.66, .11), (.70, .04)),
           }),
    _table("minigrid_32_workers", "Table tab:ablation_study_num_workers, MiniGrid with 32 workers", "minigrid",
           "solved", 32, None, _MINIGRID, {
               ("accel", 5000): ((.37, .17), (.20, .20), (.65, .09), (.33, .08), (.52, .21), (.42, .17), (.15, .15),
                                 (.00, .00), (.33, .33), (.01, .01), (.14, .13), (.20, .09), (.28, .10)),
               ("accel", 10000): ((.78, .14), (.77, .23), (.73, .07), (.45, .04), (.27, .17), (.36, .30), (.49, .29),
                                  (.51, .29), (.36, .32), (.74, .23), (.48, .27), (.48, .07), (.54, .09)),
               ("traced", 5000): ((.95, .02), (.29, .14), (.78, .02), (.33, .04), (.62, .31), (.49, .24), (.67, .33),
                                  (.65, .20), (.95, .04), (.22, .19), (.63, .29), (.58, .10), (.60, .06)),
               ("traced", 10000): ((.93, .07), (.91, .04), (.88, .05), (.59, .01), (.10, .04), (.16, .13), (.91, .09),
                                   (1.0, .00), (.99, .01), (.60, .20), (1.0, .00), (.63, .13), (.72, .09)),
           }),
    _table("perfect_maze", "Table tab:perfectmaze_performance, PerfectMaze zero-shot solved rates", "perfect_maze",
           "solved", 16, 10, _PERFECT, {
               ("dr", 10000): ((.00, .00), (.00, .00)), ("plr", 10000): ((.02, .01), (.01, .00)),
               ("add", 10000): ((.04, .04), (.02, .02)), ("accel", 10000): ((.09, .03), (.01, .01)),
               ("traced", 10000): ((.27, .07), (.10, .04)),
               ("dr", 20000): ((.02, .01), (.00, .00)), ("plr", 20000): ((.19, .09), (.12, .09)),
               ("add", 20000): ((.18, .10), (.14, .09)), ("accel", 20000): ((.20, .08), (.09, .06)),
           }),
    _table("bipedal_returns", "Table tab:bw_performance, BipedalWalker zero-shot test returns", "bipedal", "return",
           4, 5, _BIPEDAL, {
               ("dr", 10000): ((112.56, 62.99), (-19.67, 7.35), (-17.6, 7.21), (-34.39, 15.66), (-24.99, 6.76),
                               (-0.66, 12.01), (2.54, 15.44)),
               ("plr", 10000): ((131.63, 56.58), (-17.36, 5.99), (-7.23, 7.16), (-46.21, 15.69), (-27.74, 6.33),
                                (3.55, 9.91), (6.1, 10.69)),
               # the paper's ADD Mean (14.4) is not the mean of its terrains (15.68); printed as is
               ("add", 10000): ((119.43, 63.72), (3.83, 9.07), (-5.87, 9.07), (-17.8, 13.82), (-26.15, 8.49),
                                (20.61, 13.78), (14.4, 14.05)),
               ("accel", 10000): ((281.65, 5.25), (37.59, 15.0), (-38.71, 10.54), (-65.07, 7.57), (-79.18, 5.45),
                                  (161.72, 28.36), (49.67, 11.24)),
               ("accel_cenie", 10000): ((273.56, 1.5), (66.83, 17.48), (-30.4, 8.35), (-39.81, 18.75),
                                        (-60.05, 10.96), (174.92, 2.25), (64.18, _NAN)),
               ("traced", 10000): ((293.67, 3.56), (86.83, 17.96), (-29.0, 10.4), (-39.26, 11.42), (34.16, 54.58),
                                   (193.29, 21.6), (89.95, 12.95)),
               ("dr", 20000): ((68.17, 44.71), (-16.98, 5.8), (-9.11, 7.67), (-26.03, 10.98), (-25.52, 12.39),
                               (0.19, 8.18), (-1.55, 8.83)),
               ("plr", 20000): ((97.67, 61.73), (-23.7, 2.05), (-10.2, 4.5), (-48.72, 12.23), (-23.61, 2.86),
                                (-2.73, 9.51), (-1.89, 8.93)),
               ("add", 20000): ((63.64, 62.71), (10.48, 20.12), (-0.66, 9.2), (-7.65, 7.52), (3.26, 19.1),
                                (18.71, 21.59), (14.63, 21.99)),
               ("accel", 20000): ((281.85, 3.72), (59.23, 25.5), (-46.34, 5.78), (-64.89, 18.93), (-67.18, 15.56),
                                  (213.48, 7.69), (62.69, 8.91)),
               ("accel_cenie", 20000): ((275.04, 3.19), (84.09, 34.32), (-36.39, 11.48), (-45.92, 33.9),
                                        (-46.34, 176.21), (224.4, 8.63), (75.81, _NAN)),
           }),
    _table("bipedal_solved", "Table tab:bw_solved_rate, BipedalWalker zero-shot solved rates (return > 230)",
           "bipedal", "solved", 4, 5, _BIPEDAL, {
               ("dr", 10000): ((.35, .20), (.00, .00), (.00, .00), (.00, .00), (.00, .00), (.01, .01), (.06, .04)),
               ("plr", 10000): ((.43, .21), (.00, .00), (.00, .00), (.00, .00), (.00, .00), (.00, .01), (.07, .04)),
               ("add", 10000): ((.34, .21), (.01, .01), (.00, .00), (.00, .00), (.00, .00), (.01, .01), (.06, .04)),
               ("accel", 10000): ((.98, .02), (.15, .03), (.03, .02), (.00, .00), (.00, .00), (.56, .10), (.29, .02)),
               ("traced", 10000): ((1.0, .00), (.28, .05), (.03, .02), (.02, .01), (.18, .12), (.65, .08), (.36, .03)),
               ("dr", 20000): ((.16, .13), (.00, .00), (.00, .00), (.00, .00), (.00, .00), (.00, .00), (.03, .02)),
               ("plr", 20000): ((.35, .22), (.00, .00), (.00, .00), (.00, .00), (.00, .00), (.00, .00), (.06, .04)),
               # the paper prints ADD's Stump s.e. at 20k as "0.0.2"; read as 0.02
               ("add", 20000): ((.20, .20), (.04, .04), (.00, .00), (.00, .00), (.02, .02), (.03, .03), (.05, .05)),
               ("accel", 20000): ((.99, .00), (.23, .08), (.03, .01), (.02, .02), (.00, .00), (.76, .03), (.34, .03)),
           }),
)}


def paper_cells(suite: str, value: str, updates: int, algo: str) -> list[tuple[PaperTable, dict[str, Cell]]]:
    """Every paper table's numbers for ``algo`` at ``updates`` PPO updates on ``suite``
    (``value``: ``"solved"`` or ``"return"``), in :data:`PAPER_TABLES` order (the main
    16-worker tables first); empty when the paper has none."""
    return [(t, t.cells[algo, updates]) for t in PAPER_TABLES.values()
            if t.suite == suite and t.value == value and (algo, updates) in t.cells]
