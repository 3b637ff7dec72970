"""Running the recipe scripts from tests: as a subprocess, or their config in-process."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def run_recipe(name: str, *overrides: str, check: bool = True) -> subprocess.CompletedProcess:
    """``python recipes/<name>.py *overrides``; raises with the stderr tail if it fails and ``check``."""
    out = subprocess.run([sys.executable, str(RECIPES / f"{name}.py"), *overrides], capture_output=True, text=True,
                         timeout=300)
    if check and out.returncode != 0:
        raise AssertionError(out.stderr[-3000:])
    return out


def recipe_config(name: str, *overrides: str) -> dict:
    """``recipes/config/<name>.yaml`` with Hydra-style ``key=value`` overrides, as a plain dict
    (what the recipe hands to its factory, less the ``hydra`` group)."""
    from omegaconf import OmegaConf

    base = OmegaConf.load(RECIPES / "config" / f"{name}.yaml")
    base.merge_with(OmegaConf.from_dotlist(list(overrides)))
    cfg = OmegaConf.to_container(base, resolve=False)
    cfg.pop("hydra")
    return cfg


def assert_fails_before_any_work(name: str, *overrides: str, message: str, run_dir: Path) -> None:
    """The recipe exits non-zero, names ``message`` on stderr and leaves no checkpoint in ``run_dir``."""
    out = run_recipe(name, *overrides, "updates=2", f"hydra.run.dir={run_dir}", check=False)
    assert out.returncode != 0
    assert message in out.stderr, out.stderr[-2000:]
    assert not (run_dir / "checkpoint.pt").exists()
