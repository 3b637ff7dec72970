"""The report on W&B: one run (``job_type="report"``) with the report's tables, aggregates and figures.

Opt-in: ``python -m traced_rl.report ... --wandb offline`` (files under ``<report>/wandb``,
``wandb sync`` uploads them later) or ``--wandb online``; the default ``--wandb off`` logs
nothing. W&B prints nothing on the console (``wandb.Settings(silent=True)``).

One report folder, one W&B run: the run's id is kept in ``<report>/wandb/report_run_id.txt``,
and a report written again into the same folder first deletes the local files of the
previous run with that id (``<report>/wandb/offline-run-*-<id>``, ``run-*-<id>``), then
logs under the same id with ``resume="allow"``: online, the same W&B run is updated; offline,
one run directory is left, and ``wandb sync`` of it replaces the run synced before.

What goes where (docs/dashboards.md):

* summary ``aggregate/<N>/<algo>/<metric>`` (+ ``_ci_low`` / ``_ci_high``) and
  ``probability_of_improvement/<N>/<a>_vs_<b>``;
* tables ``report/solved_rate`` (and ``report/mean_return``), one row per (checkpoint, env, algo),
  and ``report/aggregates``, one row per (checkpoint, algo, metric);
* images ``report/<figure>`` and videos ``report/episode_<algo>_<env>``.
"""

from __future__ import annotations

import re
import secrets
import shutil
import warnings
from pathlib import Path
from typing import Any

__all__ = ["RUN_ID_FILE", "log_report", "report_run_id"]

#: the file under ``<report>/wandb`` that holds the report's W&B run id
RUN_ID_FILE = "report_run_id.txt"
_ID = re.compile(r"^[a-z0-9]{8,32}$")


def report_run_id(wandb_dir: Path) -> str:
    """The W&B run id of the report whose W&B folder is ``wandb_dir``: the one saved there,
    or a new random one (saved)."""
    path = wandb_dir / RUN_ID_FILE
    if path.is_file():
        saved = path.read_text().strip()
        if _ID.match(saved):
            return saved
    run_id = secrets.token_hex(6)
    wandb_dir.mkdir(parents=True, exist_ok=True)
    path.write_text(run_id + "\n")
    return run_id


def _forget_previous_run(wandb_dir: Path, run_id: str) -> None:
    """Delete the local files of earlier runs with ``run_id`` (and a ``latest-run`` link to them)."""
    for old in wandb_dir.iterdir():
        if old.is_dir() and not old.is_symlink() and re.fullmatch(rf"(offline-)?run-\d{{8}}_\d{{6}}-{run_id}", old.name):
            shutil.rmtree(old)
    latest = wandb_dir / "latest-run"
    if latest.is_symlink() and not latest.exists():
        latest.unlink()


def log_report(report: Any, *, mode: str, project: str, config: dict) -> str | None:
    """Log a finished report (``traced_rl.eval.report._Report``) to its W&B run, replacing
    the run an earlier report in the same folder logged; returns the run's directory, or
    ``None`` with a warning when W&B cannot start (the report stays)."""
    wandb_dir = Path(report.out) / "wandb"
    try:
        import wandb

        run_id = report_run_id(wandb_dir)
        _forget_previous_run(wandb_dir, run_id)
        run = wandb.init(project=project, job_type="report", dir=str(report.out), mode=mode, config=config,
                         name=f"report-{Path(report.out).resolve().name}", id=run_id, resume="allow",
                         reinit="create_new", settings=wandb.Settings(silent=True))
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
