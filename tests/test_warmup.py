"""The buffer warm-up is visible and a stalled one warns, naming the settings behind it."""

from __future__ import annotations

import warnings
from types import SimpleNamespace

import pytest
import torch

from traced_rl.curriculum import LevelBuffer
from traced_rl.envs.maze import EmptyRoomGenerator
from traced_rl.train.session import WarmupWatch

CFG = {"collector": {"rollout_length": 256}, "env": {"max_steps": 250}}


def watch(capacity: int = 100, **cfg) -> tuple[WarmupWatch, LevelBuffer]:
    buf = LevelBuffer(capacity=capacity, min_fill=0.5, seed=0)
    config = {"collector": {**CFG["collector"], **cfg.get("collector", {})}, "env": {**CFG["env"], **cfg.get("env", {})}}
    return WarmupWatch(SimpleNamespace(buffer=buf), config, patience=10, horizon=100), buf


def add(buf: LevelBuffer, n: int, seed: int) -> None:
    buf.insert_batch(EmptyRoomGenerator(9, seed=seed).sample(n), torch.rand(n))


def test_progress_text_counts_levels_until_the_buffer_is_warm():
    w, buf = watch()
    assert w.text() == "warm-up: levels 0/50"
    add(buf, 20, 0)
    assert w.text() == "warm-up: levels 20/50"
    add(buf, 30, 1)
    assert w.text() is None and not w.warming_up


def test_progress_text_says_how_long_the_warm_up_has_left():
    now = [100.0]
    buf = LevelBuffer(capacity=100, min_fill=0.5, seed=0)
    w = WarmupWatch(SimpleNamespace(buffer=buf), CFG, clock=lambda: now[0])
    add(buf, 20, 0)
    now[0] += 10.0  # 20 levels in 10 s: 30 more take 15 s
    assert w.text() == "warm-up: levels 20/50 (~15 s left)"
    now[0] += 290.0  # 20 levels in 300 s: 30 more take 450 s
    assert w.text() == "warm-up: levels 20/50 (~8 min left)"


def test_a_stalled_warm_up_warns_with_the_settings_and_a_healthy_one_does_not():
    w, buf = watch()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning while the buffer fills fast enough
        for c in range(10):
            add(buf, 1, c)  # 1 level per cycle: 40 to go in <= 100 cycles
            w.after_cycle(stepped=False)
    w, buf = watch()
    for _ in range(9):
        w.after_cycle(stepped=False)
    with pytest.warns(RuntimeWarning, match=r"no PPO update in 10 cycles: the level buffer holds 0/50 levels .*"
                                            r"never at this rate.*collector.rollout_length=256"):
        w.after_cycle(stepped=False)


@pytest.mark.filterwarnings("error::RuntimeWarning:traced_rl.train.session")
def test_a_rollout_shorter_than_an_episode_warns_up_front():
    with pytest.warns(RuntimeWarning, match=r"collector.rollout_length \(16\) < env.max_steps \(250\)"):
        watch(collector={"rollout_length": 16})
    w, _ = watch()
    assert w.text() is not None  # the default lengths give no warning (checked by the filter below)


def test_no_warm_up_without_a_buffer():
    w = WarmupWatch(SimpleNamespace(buffer=None), CFG)
    w.after_cycle(stepped=False)
    assert w.text() is None
