"""Baselines and the gdm-eval command."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gdm_edge.env import EnvConfig
from gdm_edge.errors import ModelMismatchError
from gdm_edge.grid import Grid, Obstacle
from train.baselines import GreedyPolicy, LawnmowerPolicy, RandomPolicy, lawnmower_actions
from train.evaluate import evaluate

ROOT = Path(__file__).resolve().parents[1]


def gdm_eval(*args):
    return subprocess.run([sys.executable, "-c", "from train.eval_cli import cli; cli()", *args],
                          capture_output=True, text=True, timeout=300)


def test_random_stays_in_grid_and_greedy_never_revisits_when_it_can_avoid_it():
    cfg = EnvConfig(obstacle=True)
    r = evaluate(RandomPolicy(1), cfg, "neutral", 50, seed=2, progress=False).per_episode
    g = evaluate(GreedyPolicy(1), cfg, "neutral", 50, seed=2, progress=False).per_episode
    assert g["unique_cells"].mean() > r["unique_cells"].mean() + 20  # greedy beats it on coverage


def _lockstep(policy, cfg: EnvConfig, B: int, seed: int, check) -> None:
    """Run ``policy`` on the batched env beside one numpy GDMEnv per episode (the reference), calling
    ``check(numpy_env, action)`` before each step, and hold the two envs' rewards equal."""
    import torch

    from gdm_edge.env import GDMEnv
    from train.batched_env import BatchedGDMEnv

    seeds = [(seed, k) for k in range(B)]
    be = BatchedGDMEnv(cfg, "all", B, dtype=torch.float64)
    obs = be.reset(seeds)
    envs = [GDMEnv(cfg, "all") for _ in range(B)]
    for e, s in zip(envs, seeds):
        e.reset(seed=s)
    for _ in range(cfg.budget):
        acts = policy.act(be, obs)
        for e, a in zip(envs, acts.tolist()):
            check(e, a)
        obs, r, _ = be.step(acts)
        np.testing.assert_allclose(r.numpy(), [e.step(a)[1] for e, a in zip(envs, acts.tolist())], atol=1e-10)


@pytest.mark.parametrize("obstacle", [False, True])
def test_greedy_takes_a_move_of_highest_eq3_reward_by_the_numpy_env(obstacle):
    """Every step, the move greedy picks earns the most the numpy GDMEnv (the reference) offers, so it
    never revisits while an unvisited free neighbour exists; and its ties are broken both ways."""
    picked_among_ties = set()

    def check(e, a):
        r = e.action_rewards()
        assert r[a] >= r.max() - 1e-9, (r, a)
        fresh = [b for b in np.flatnonzero(e.valid_actions()) if not e.visited[e.grid.move(e.cell, int(b))[0]]]
        if fresh:
            assert a in fresh
        ties = tuple(np.flatnonzero(r >= r.max() - 1e-9))
        if len(ties) > 1:
            picked_among_ties.add((ties, a))

    _lockstep(GreedyPolicy(5), EnvConfig(obstacle=obstacle), 8, 3, check)
    assert len({a for _, a in picked_among_ties}) > 1  # not always the first of the tied moves


def test_random_picks_only_valid_moves_uniformly():
    """Random never picks a blocked move (off the grid or into the obstacle), and picks each valid one
    about equally often: a chi-square test of the choices against uniform over the valid moves."""
    from scipy.stats import chisquare

    counts: dict[tuple, np.ndarray] = {}

    def check(e, a):
        valid = e.valid_actions()
        assert valid[a], (e.cell, a, valid)
        key = tuple(np.flatnonzero(valid))
        counts.setdefault(key, np.zeros(4, int))[a] += 1

    _lockstep(RandomPolicy(2), EnvConfig(obstacle=True), 16, 4, check)
    interior = counts[(0, 1, 2, 3)]
    assert interior.sum() > 800 and chisquare(interior).pvalue > 1e-3, interior
    assert any(len(k) < 4 for k in counts)  # it met the grid's edges and the obstacle


@pytest.mark.parametrize("mean_weight", [0.0, 0.5])
def test_the_limit_samples_the_free_unvisited_cell_of_highest_variance_by_the_numpy_gp(mean_weight):
    """LimitPolicy and BatchedGDMEnv.step_to (the teleporting quality limit) against a numpy replay:
    each step's cell has the highest posterior variance of the free unvisited cells of the numpy GP,
    its reward is Eq. 3 there (σ² + λ·μ²), and the final metrics are the numpy GP's. A teleport onto a
    visited cell costs the revisit penalty and adds no observation."""
    import torch

    from gdm_edge.env import GDMEnv, final_metrics
    from gdm_edge.gp import GPConfig
    from train.baselines import LimitPolicy
    from train.batched_env import BatchedGDMEnv

    cfg = EnvConfig(obstacle=True, gp=GPConfig(mean_weight=mean_weight))
    B = 4
    seeds = [(6, k) for k in range(B)]
    be = BatchedGDMEnv(cfg, "all", B, dtype=torch.float64)
    obs = be.reset(seeds)
    envs = [GDMEnv(cfg, "all") for _ in range(B)]
    for e, s in zip(envs, seeds):
        e.reset(seed=s)
    totals = np.zeros(B)
    free = envs[0].free.ravel()
    for step in range(cfg.budget):
        cells = LimitPolicy().act(be, obs)
        if step == 10:
            cells[0] = envs[0].grid.index(envs[0].path[0])  # the start cell, visited
        want = []
        for b, (e, c) in enumerate(zip(envs, cells.tolist())):
            var = e.gp.var.copy()
            seen = e.visited.ravel()
            if b == 0 and step == 10:
                assert seen[c]
                want.append(cfg.gp.revisit_penalty)
                continue
            var[seen | ~free] = -np.inf
            assert var[c] >= var.max() - 1e-9, (step, b, c, int(np.argmax(var)))
            want.append(var[c] + mean_weight * e.gp.mean[c] ** 2)
            cell = divmod(c, e.grid.size)
            e._sense(cell)
            e.path.append(cell)
        obs, r, _ = be.step_to(cells)
        np.testing.assert_allclose(r.numpy(), want, atol=1e-10)
        totals += want
    m = be.metrics()
    np.testing.assert_allclose(m["reward"].numpy(), totals, atol=1e-8)
    for b, e in enumerate(envs):
        mse, unc = final_metrics(e.gp.mean, e.gp.var, e.truth, e.free)
        assert m["mse"][b].item() == pytest.approx(mse, rel=1e-9, abs=1e-12)
        assert m["uncertainty"][b].item() == pytest.approx(unc, rel=1e-9, abs=1e-12)
        assert m["unique_cells"][b].item() == int(e.visited.sum()) == cfg.budget + 1 - (b == 0)


def test_lawnmower_sweeps_around_the_obstacle():
    grid = Grid(16, Obstacle(6, 7, 3, 2))
    acts = lawnmower_actions(grid, (0, 0), 77, 4)
    cell, seen = (0, 0), {(0, 0)}
    for a in acts:
        cell, blocked = grid.move(cell, int(a))
        assert not blocked
        seen.add(cell)
    assert len(seen) >= 70
    ep = evaluate(LawnmowerPolicy(spacing=4), EnvConfig(obstacle=True), "neutral", 4, progress=False).per_episode
    assert np.all(ep["unique_cells"] == len(seen))


def test_evaluation_is_deterministic_and_batch_independent():
    a = evaluate(GreedyPolicy(0), EnvConfig(), "all", 40, seed=7, batch_size=40, progress=False).per_episode
    b = evaluate(GreedyPolicy(0), EnvConfig(), "all", 40, seed=7, batch_size=40, progress=False).per_episode
    c = evaluate(RandomPolicy(0), EnvConfig(), "all", 40, seed=7, batch_size=13, progress=False).per_episode
    d = evaluate(RandomPolicy(0), EnvConfig(), "all", 40, seed=8, batch_size=13, progress=False).per_episode
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(c["mse"], d["mse"])


@pytest.mark.parametrize("cls", [GreedyPolicy, RandomPolicy])
def test_random_choices_are_per_episode_whatever_the_batch(cls):
    """A policy's random choices (greedy's tie-breaks, random's moves) come from each episode's
    own stream: episode k plays the same whether it shares a batch of 40, of 13 or of 1."""
    full = evaluate(cls(3), EnvConfig(), "all", 40, seed=7, batch_size=40, progress=False).per_episode
    for bs in (13, 1):
        part = evaluate(cls(3), EnvConfig(), "all", 40, seed=7, batch_size=bs, progress=False).per_episode
        for k in full:
            np.testing.assert_array_equal(full[k], part[k])
    other = evaluate(cls(4), EnvConfig(), "all", 40, seed=7, batch_size=40, progress=False).per_episode
    assert not np.array_equal(full["reward"], other["reward"])  # the policy's seed does choose


def test_gdm_eval_json_contract():
    p = gdm_eval("--policy", "greedy", "--gas", "B", "--episodes", "20", "--seed", "1", "--threads", "1", "--json",
                 "--no-progress")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert {"policy", "gas", "episodes", "obstacle", "metrics"} <= set(out)
    assert out["gas"] == "moderately_unstable" and out["episodes"] == 20 and out["obstacle"] is False
    for k in ("reward", "unique_cells", "mse", "uncertainty"):
        assert set(out["metrics"][k]) == {"mean", "std"}


def test_gdm_eval_per_episode_csv_rows_are_the_episodes(tmp_path):
    """--per-episode: one row per episode, whose metrics give the printed means, and whose gas is the
    one the numpy env draws for that episode's seed (an independent reading of the same stream)."""
    import csv

    from gdm_edge.env import GDMEnv

    f = tmp_path / "eps.csv"
    args = ("--policy", "greedy", "--gas", "very_unstable,neutral", "--episodes", "12", "--seed", "3",
            "--batch-size", "5", "--threads", "1", "--json", "--no-progress", "--per-episode", str(f))
    p = gdm_eval(*args)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    rows = list(csv.DictReader(f.open()))
    assert [int(r["episode"]) for r in rows] == list(range(12)) and {r["seed"] for r in rows} == {"3"}
    for k in ("reward", "unique_cells", "mse", "uncertainty"):
        assert np.mean([float(r[k]) for r in rows]) == pytest.approx(out["metrics"][k]["mean"], rel=1e-12)
    env = GDMEnv(EnvConfig(), gas="very_unstable,neutral")
    drawn = []
    for r in rows:
        env.reset(seed=(3, int(r["episode"])))
        drawn.append(env.plume.gas)
    assert [r["gas"] for r in rows] == drawn and len(set(drawn)) == 2
    # an existing file is kept unless --overwrite
    before = f.read_text()
    p = gdm_eval(*args)
    assert p.returncode == 2 and "exists (a per-episode CSV of 12 episodes); pass another --per-episode, or " \
        "--overwrite" in p.stderr and f.read_text() == before
    assert gdm_eval(*args, "--overwrite").returncode == 0 and f.read_text() == before  # same seeds, same rows


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--gas", "argon"], "argon"),
        (["--grid-size", "1"], "grid_size"),
        (["--budget", "0"], "budget"),
        (["--start-cell", "16,0"], "start_cell"),
        (["--obstacle", "--start-cell", "7,7"], "start_cell"),
        (["--episodes", "-3"], "--episodes"),
        (["--threads", "0"], "--threads"),
        (["--policy", "nonsense"], "nonsense"),
        (["--policy", "missing.pt"], "missing.pt"),
        (["--per-episode", "/no/such/dir/eps.csv"], "eps.csv: its directory does not exist"),
        # a folder that exists but takes no files: refused before the episodes (was a traceback after them)
        pytest.param(["--per-episode", "/proc/eps.csv"], "/proc/eps.csv: cannot write there",
                     marks=pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs Linux's /proc")),
    ],
)
def test_gdm_eval_bad_input_exits_2_with_one_line(args, needle):
    base = {"--policy": "random", "--episodes": "5"}
    argv = []
    for k, v in base.items():
        if k not in args:
            argv += [k, v]
    p = gdm_eval(*argv, *args, "--no-progress")
    assert p.returncode == 2
    lines = [ln for ln in p.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], p.stderr
    assert "Traceback" not in p.stderr


def test_eval_config_file_is_laid_over_the_model_s_environment(tmp_path):
    """`gdm-eval --policy model.pt --config env.toml`, the file setting only the obstacle: the model's
    budget, start cell, concentration scale and GP stay (before, the file's table replaced the model's
    environment, so the policy was scored with wrongly scaled observations, another budget and GP)."""
    import torch

    from gdm_edge.gp import GPConfig
    from train.checkpoint import save_model
    from train.eval_cli import build_parser
    from train.policies import load_policy
    from train.qnet import QNet
    from train.train_config import QNetConfig

    env = EnvConfig(budget=40, start_cell=(5, 5), conc_scale=4.0, gp=GPConfig(mode="fixed", length_scale=3.0))
    torch.manual_seed(0)
    save_model(tmp_path / "m.pt", QNet(16, QNetConfig(conv1_channels=4, conv2_channels=4, hidden=(8,))), env, ["neutral"])
    (tmp_path / "env.toml").write_text("[env]\nobstacle = true\n")
    args = build_parser().parse_args(["--policy", str(tmp_path / "m.pt"), "--config", str(tmp_path / "env.toml")])
    _, cfg = load_policy(args.policy, args)
    assert cfg.obstacle and cfg.budget == 40 and tuple(cfg.start_cell) == (5, 5) and cfg.conc_scale == 4.0
    assert cfg.gp.mode == "fixed" and cfg.gp.length_scale == 3.0
    args = build_parser().parse_args(["--policy", str(tmp_path / "m.pt"), "--config", str(tmp_path / "env.toml"),
                                      "--budget", "12"])
    assert load_policy(args.policy, args)[1].budget == 12  # flags still win
    # the concentration scale is the model's input encoding, as its grid size is: a file may not change it
    (tmp_path / "cs.toml").write_text("[env]\nconc_scale = 0.5\n")
    args = build_parser().parse_args(["--policy", str(tmp_path / "m.pt"), "--config", str(tmp_path / "cs.toml")])
    with pytest.raises(ModelMismatchError, match="conc_scale"):
        load_policy(args.policy, args)


def test_eval_config_with_env_beside_other_keys_is_read_as_a_training_config(tmp_path):
    """A file with [env] beside other keys is a gdm-train config: its [env] is used, its training
    fields are allowed, and a key no training config has (a typo) is refused, not silently ignored."""
    from gdm_edge.errors import ConfigError
    from train.envconfig_cli import env_config_from
    from train.eval_cli import build_parser

    def cfg_of(text):
        (tmp_path / "c.toml").write_text(text)
        return env_config_from(build_parser().parse_args(["--policy", "random", "--config", str(tmp_path / "c.toml")]))

    assert cfg_of("episodes = 10\nlr = 0.01\n[env]\nbudget = 30\n").budget == 30
    assert cfg_of((ROOT / "train" / "configs" / "paper.toml").read_text()).budget == EnvConfig().budget
    with pytest.raises(ConfigError, match="budegt"):
        cfg_of("budegt = 50\n[env]\nobstacle = true\n")
