"""The columns of the results table of ``python -m traced_rl.eval`` (one row per episode).

Its own module so that the writer (:mod:`traced_rl.eval.cli`) and the readers
(:mod:`traced_rl.eval.tables`, :mod:`traced_rl.eval.report`) share it without importing
each other.
"""

from __future__ import annotations

__all__ = ["COLUMNS"]

#: the columns of the results table, in order
COLUMNS: tuple[str, ...] = ("algo", "seed", "checkpoint", "env", "episode", "return", "solved", "length",
                            "normalized_return", "suite", "run")
