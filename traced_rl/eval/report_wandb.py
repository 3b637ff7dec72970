"""The report on W&B: a new run (``job_type="report"``) with the report's tables, aggregates and figures.

Offline by default (``mode="offline"``, files under ``<report>/wandb``, ``wandb sync`` uploads
them later). What goes where (docs/dashboards.md):

* summary ``aggregate/<N>/<algo>/<metric>`` (+ ``_ci_low`` / ``_ci_high``) and
  ``probability_of_improvement/<N>/<a>_vs_<b>``;
* tables ``report/solved_rate`` (and ``report/mean_return``), one row per (checkpoint, env, algo),
  and ``report/aggregates``, one row per (checkpoint, algo, metric);
* images ``report/<figure>`` and videos ``report/episode_<algo>_<env>``.
"""

from __future__ import annotations

import warnings
from typing import Any

__all__ = ["log_report"]


def log_report(report: Any, *, mode: str, project: str, config: dict) -> str | None:
    """Log a finished report (``traced_rl.eval.report._Report``) to a new W&B run; returns
    its directory, or ``None`` with a warning when W&B cannot start (the report stays)."""
    try:
        import wandb

        run = wandb.init(project=project, job_type="report", dir=str(report.out), mode=mode, config=config,
                         name=f"report-{report.out.resolve().name}", reinit=True)
    except Exception as err:  # noqa: BLE001 - a report without W&B is still a report
        warnings.warn(f"W&B could not start ({err!r}); the report is only on disk", stacklevel=2)
        return None
    try:
        data: dict[str, Any] = {}
        for name in ("solved_rate", "mean_return"):
            if name in report.tables:
                rows = [[ckpt, env, algo, *cell] for ckpt, table in report.tables[name].items()
                        for env, cells in table.items() for algo, cell in cells.items()]
                data[f"report/{name}"] = wandb.Table(columns=["checkpoint", "env", "algo", "mean", "se", "seeds"],
                                                     data=rows)
        agg = [[int(key.split("_")[1]), algo, metric, *values] for key, table in report.tables.items()
               if key.startswith("aggregates_") for algo, metrics in table.items() for metric, values in metrics.items()]
        if agg:
            data["report/aggregates"] = wandb.Table(columns=["checkpoint", "algo", "metric", "point", "ci_low",
                                                             "ci_high"], data=agg)
        data.update({f"report/{key}": wandb.Image(str(path)) for key, path in report.images.items()})
        data.update({f"report/{key}": wandb.Video(str(path), format="gif") for key, path in report.gifs.items()})
        run.log(data)
        run.summary.update(report.summary)
        return run.dir
    finally:
        run.finish()
