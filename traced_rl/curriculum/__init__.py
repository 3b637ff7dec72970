"""The curriculum: a Task Priority level buffer, Co-Learnability, and ACCEL's edit selection."""

from traced_rl.curriculum.buffer import LevelBuffer
from traced_rl.curriculum.colearn import (
    PaperCoLearnability,
    ReferenceCoLearnability,
    make_colearnability,
)
from traced_rl.curriculum.config import PRESETS, CurriculumConfig
from traced_rl.curriculum.editing import reference_edit_statistic, select_for_editing
from traced_rl.curriculum.sampler import TaskPrioritySampler

__all__ = [
    "PRESETS",
    "CurriculumConfig",
    "LevelBuffer",
    "PaperCoLearnability",
    "ReferenceCoLearnability",
    "TaskPrioritySampler",
    "make_colearnability",
    "reference_edit_statistic",
    "select_for_editing",
]
