"""Evaluation: zero-shot solved rates on the held-out suites, rliable aggregates (``aggregate.py``)."""

from traced_rl.eval.heldout import (
    OFFICIAL_WORKERS,
    PROTOCOLS,
    check_protocol,
    evaluate_entry,
    evaluate_maze,
    evaluate_suite,
    first_episode_stats,
    held_out_env,
    run_episodes,
)

__all__ = ["PROTOCOLS", "OFFICIAL_WORKERS", "check_protocol", "run_episodes", "evaluate_entry", "evaluate_maze",
           "evaluate_suite", "first_episode_stats", "held_out_env"]
