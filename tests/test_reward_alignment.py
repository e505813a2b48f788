"""scripts/reward_alignment.py's look-ahead planner: its value of a move sequence is what the
environment pays for it (GP mode 'fixed', where the variance does not depend on the values), and
depth 1 is greedy."""

from __future__ import annotations

import copy
import importlib.util
import itertools
from pathlib import Path

import numpy as np
import pytest

from gdm_edge.env import EnvConfig, GDMEnv
from gdm_edge.gp import GPConfig

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("reward_alignment", ROOT / "scripts" / "reward_alignment.py")
ra = importlib.util.module_from_spec(spec)
spec.loader.exec_module(ra)


@pytest.mark.parametrize("start_moves", [0, 9])
def test_sequence_value_is_what_the_environment_pays(start_moves):
    env = GDMEnv(EnvConfig(gp=GPConfig(mode="fixed", length_scale=2.0)), "neutral")
    env.reset(seed=(0, 3))
    for a in [3, 3, 1, 1, 2, 0, 3, 1, 1][:start_moves]:  # some visited cells, and a wall nearby at the start
        env.step(a)
    cov = env.gp.covariance()
    for seq in itertools.product(range(4), repeat=3):
        sim = copy.deepcopy(env)
        paid = sum(sim.step(a)[1] for a in seq)
        assert ra.sequence_value(env, seq, cov) == pytest.approx(paid, abs=1e-9), seq


def test_depth_one_is_greedy():
    env = GDMEnv(EnvConfig(), "very_stable")
    for k in range(3):
        env.reset(seed=(1, k))
        for _ in range(20):
            r = env.action_rewards()
            if np.sum(r == r.max()) == 1:  # a unique best move: both must take it
                assert ra.lookahead_action(env, 1) == ra.greedy_action(env) == int(np.argmax(r))
            env.step(ra.greedy_action(env))
