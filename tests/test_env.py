"""The numpy episode, the batched torch copy, determinism and the Gymnasium wrapper."""

import numpy as np
import pytest
import torch

from gdm_edge.env import EnvConfig, GDMEnv, final_metrics
from gdm_edge.errors import ConfigError
from gdm_edge.gp import GPConfig
from train.batched_env import BatchedGDMEnv

CONFIGS = {
    "fixed": EnvConfig(gp=GPConfig(mode="fixed")),
    "fit+obstacle": EnvConfig(obstacle=True, gp=GPConfig(mode="fit")),
    "small": EnvConfig(grid_size=6, budget=10, start_cell=(2, 3)),
    "fit+mean_weight": EnvConfig(gp=GPConfig(mode="fit", mean_weight=0.5)),
}


@pytest.mark.parametrize("name", CONFIGS)
def test_batched_env_equals_numpy_core(name):
    cfg = CONFIGS[name]
    B = 6
    seeds = [(9, k) for k in range(B)]
    be = BatchedGDMEnv(cfg, "all", B, dtype=torch.float64)
    obs_b = be.reset(seeds)
    envs = [GDMEnv(cfg, "all") for _ in range(B)]
    obs_n = [e.reset(seed=s) for e, s in zip(envs, seeds)]
    np.testing.assert_array_equal(obs_b.numpy(), np.stack(obs_n))
    rng = np.random.default_rng(1)
    for _ in range(cfg.budget):
        acts = rng.integers(0, 4, size=B)
        np.testing.assert_allclose(be.action_rewards().numpy(), np.stack([e.action_rewards() for e in envs]), atol=1e-10)
        obs_b, r_b, done_b = be.step(torch.as_tensor(acts))
        steps = [e.step(a) for e, a in zip(envs, acts)]
        np.testing.assert_array_equal(obs_b.numpy(), np.stack([s[0] for s in steps]))
        np.testing.assert_allclose(r_b.numpy(), [s[1] for s in steps], atol=1e-10)
        assert done_b == steps[0][2]
    m = be.metrics()
    for k in ("reward", "unique_cells", "mse", "uncertainty"):
        np.testing.assert_allclose(m[k].numpy(), [e.metrics()[k] for e in envs], atol=1e-9, rtol=1e-9)
    # each candidate length scale's map, scored as the numpy env scores the one in use
    want = [[final_metrics(e.gp.mean_c[c], e.gp.var, e.truth, e.free)[0] for c in range(len(e.gp.ells))] for e in envs]
    np.testing.assert_allclose(be.candidate_mse().numpy(), want, atol=1e-9, rtol=1e-9)
    np.testing.assert_array_equal(m["mse"].numpy(), be.candidate_mse().numpy()[np.arange(B), be.best().numpy()])
    assert [be.gas_index[b].item() for b in range(B)] != [0] * B  # 'all' drew several gases


def test_reward_is_eq3():
    cfg = EnvConfig(gp=GPConfig(mode="fixed"))
    env = GDMEnv(cfg, "neutral", seed=0)
    env.reset()
    var_before = env.gp.var.copy()
    _, r, _, _ = env.step(1)  # DOWN to (1, 0): unvisited, reward is its prior-conditioned variance
    assert r == pytest.approx(var_before[env.grid.index((1, 0))])
    _, r, _, _ = env.step(0)  # back UP: revisit
    assert r == -4.0
    _, r, _, _ = env.step(0)  # UP off the grid: blocked, stays
    assert r == -4.0 and env.cell == (0, 0)


def test_mean_weight_reward_is_variance_plus_lambda_mean_squared_against_sklearn():
    """σ²(t) + λ·μ(t)² of the cell entered, with μ and σ² of scikit-learn's GP on the samples so far."""
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel

    lam = 0.7
    gp = GPConfig(mode="fixed", length_scale=2.0, mean_weight=lam)
    env = GDMEnv(EnvConfig(gp=gp), "neutral", seed=3)
    env.reset()
    rng = np.random.default_rng(0)
    coords = env.grid.coords()
    checked = 0
    for _ in range(30):
        cells = [env.grid.index(c) for c in dict.fromkeys(env.path)]  # the sensed cells, in order
        oracle = GaussianProcessRegressor(ConstantKernel(gp.beta**2, "fixed") * RBF(gp.length_scale, "fixed"),
                                          alpha=gp.noise, optimizer=None).fit(coords[cells], env.truth.ravel()[cells])
        mu, sd = oracle.predict(coords, return_std=True)
        a = int(rng.integers(4)) if _ % 5 == 4 else int(np.argmax(env.action_rewards()))  # mostly fresh cells
        target, blocked = env.grid.move(env.cell, a)
        fresh = not blocked and not env.visited[target]
        _, r, _, _ = env.step(a)
        i = env.grid.index(target)
        assert r == pytest.approx(sd[i] ** 2 + lam * mu[i] ** 2 if fresh else -4.0, abs=1e-7)
        checked += fresh
    assert checked >= 20 and env.truth.max() > 0.5  # enough fresh cells, and a plume that the mean term sees


def test_determinism_same_seed_same_episode_other_seed_other_field():
    def run(seed):
        env = GDMEnv(EnvConfig(), "all", seed=seed)
        env.reset()
        rng = np.random.default_rng(0)
        while True:
            _, _, done, info = env.step(int(rng.integers(4)))
            if done:
                return env.truth.copy(), list(env.path), info

    a, b, c = run(4), run(4), run(5)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1] == b[1] and a[2] == b[2]
    assert not np.array_equal(a[0], c[0])


@pytest.mark.parametrize(
    "kwargs,field",
    [({"budget": 0}, "budget"), ({"grid_size": 1}, "grid_size"), ({"start_cell": (16, 2)}, "start_cell"),
     ({"obstacle": True, "start_cell": (7, 7)}, "start_cell"),
     # a block of no cells trained with no obstacle while its metadata said obstacle: true
     ({"obstacle": True, "obstacle_shape": (0, 0)}, "obstacle_shape"),
     ({"obstacle": True, "obstacle_shape": (-1, 2)}, "obstacle_shape"),
     ({"obstacle": True, "obstacle_cell": (15, 15)}, "obstacle_shape"),  # 3x2 from there leaves the grid
     ({"conc_scale": 1e-39}, "conc_scale")],  # a reading / 1e-39 is inf in float32: refused only mid-flight
)
def test_env_config_rejects_bad_values(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        EnvConfig(**kwargs)


@pytest.mark.parametrize("lam", [-1.0, float("nan"), float("inf")])
def test_mean_weight_must_be_finite_and_not_negative(lam):
    with pytest.raises(ConfigError, match="gp.mean_weight"):
        GPConfig(mean_weight=lam)


def test_gymnasium_check_env():
    from gymnasium.utils.env_checker import check_env

    from train.gym_env import GDMGymEnv

    env = GDMGymEnv(EnvConfig(grid_size=8, budget=12, start_cell=(3, 3)))
    check_env(env, skip_render_check=True)
    env.reset(seed=1)
    ends = [env.step(int(np.flatnonzero(env.core.valid_actions())[0]))[2:4] for _ in range(12)]
    # the budget is a time limit (gdm-train bootstraps the last move): truncated, never terminated
    assert ends == [(False, False)] * 11 + [(False, True)]
    o1, _ = env.reset(seed=3)
    t1 = env.core.truth.copy()
    o2, _ = env.reset(seed=3)
    np.testing.assert_array_equal(o1, o2)
    # the seed chooses the field (the reset observation shows one cell of it, zero in half of them)
    np.testing.assert_array_equal(env.core.truth, t1)
    acts = [1, 3, 1, 3, 0, 2]  # down, right, down, right, up, left from (3, 3)
    r1 = [env.step(a)[1] for a in acts]
    env.reset(seed=3)
    assert [env.step(a)[1] for a in acts] == r1
    env.reset(seed=4)
    assert not np.array_equal(env.core.truth, t1)


def test_environments_made_alike_draw_alike_and_the_seed_chooses():
    """Every environment owns a seeded Generator: reset() with no seeds (the batched env draws each
    episode's seed from its own Generator) gives the same fields for the same env seed, the default
    included, and other fields for another."""
    cfg = EnvConfig()

    def fields(**kw):
        e = BatchedGDMEnv(cfg, "all", 4, dtype=torch.float64, **kw)
        e.reset()
        first = (e.truth.clone(), list(e.seeds))
        e.reset()
        return first, (e.truth.clone(), list(e.seeds))

    (a1, a2), (b1, b2) = fields(seed=7), fields(seed=7)
    for x, y in ((a1, b1), (a2, b2)):
        torch.testing.assert_close(x[0], y[0], rtol=0, atol=0)
        assert x[1] == y[1]
    assert a1[1] != a2[1]  # the next episodes are new ones
    (c1, _), (d1, _) = fields(seed=8), fields()
    assert c1[1] != a1[1] and not torch.equal(c1[0], a1[0])
    assert d1[1] == fields()[0][1]  # the default seed is a seed
    n1, n2 = GDMEnv(cfg, "all"), GDMEnv(cfg, "all")
    n1.reset()
    n2.reset()
    np.testing.assert_array_equal(n1.truth, n2.truth)
