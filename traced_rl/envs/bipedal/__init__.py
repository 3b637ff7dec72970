"""The BipedalWalker domain on POET terrain: levels, gymnasium walker, TorchRL envs, generators, editor, held-out suite."""

from traced_rl.envs.bipedal.env import ACTION_DIM, OBS_DIM, BipedalLevelEnv
from traced_rl.envs.bipedal.generators import (
    BipedalEditor,
    EasyGenerator,
    FullGenerator,
    make_generator,
)
from traced_rl.envs.bipedal.level import (
    BAND_NAMES,
    EASY_HIGH,
    EASY_LOW,
    FULL_HIGH,
    FULL_LOW,
    METRIC_NAMES,
    PARAM_NAMES,
    BipedalLevel,
    band_names,
    check_params,
)
from traced_rl.envs.bipedal.parallel import ParallelBipedalEnv, make_parallel_bipedal_env
from traced_rl.envs.bipedal.suite import (
    SOLVED_THRESHOLD,
    SUITES,
    HeldOutTerrain,
    get_terrain,
    load_bipedal_suite,
    load_suite,
)
from traced_rl.envs.bipedal.walker import (
    MAX_EPISODE_STEPS,
    ParamBipedalWalker,
    TerrainPlan,
    make_walker,
    plan_terrain,
)

__all__ = [
    "ACTION_DIM",
    "BAND_NAMES",
    "BipedalEditor",
    "BipedalLevel",
    "BipedalLevelEnv",
    "EASY_HIGH",
    "EASY_LOW",
    "EasyGenerator",
    "FULL_HIGH",
    "FULL_LOW",
    "FullGenerator",
    "HeldOutTerrain",
    "MAX_EPISODE_STEPS",
    "METRIC_NAMES",
    "OBS_DIM",
    "PARAM_NAMES",
    "ParallelBipedalEnv",
    "ParamBipedalWalker",
    "SOLVED_THRESHOLD",
    "SUITES",
    "TerrainPlan",
    "band_names",
    "check_params",
    "get_terrain",
    "load_bipedal_suite",
    "load_suite",
    "make_generator",
    "make_parallel_bipedal_env",
    "make_walker",
    "plan_terrain",
]
