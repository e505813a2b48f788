"""scripts/path_oracle.py: the hindsight beam search finds the exhaustive optimum on small grids,
IncrementalGP.copy is independent of its parent, and the oracle's MSE is the environment's for the path."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from gdm_edge.env import EnvConfig, GDMEnv, final_metrics
from gdm_edge.gp import GPConfig, IncrementalGP
from gdm_edge.grid import Grid, Obstacle

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("path_oracle", ROOT / "scripts" / "path_oracle.py")
po = importlib.util.module_from_spec(spec)
spec.loader.exec_module(po)


def bump(grid: Grid, centre, width: float, height: float = 5.0) -> np.ndarray:
    c = grid.coords().reshape(grid.size, grid.size, 2)
    return height * np.exp(-0.5 * ((c[..., 0] - centre[0]) ** 2 + (c[..., 1] - centre[1]) ** 2) / width**2)


def path_mse(grid: Grid, gp_config: GPConfig, truth, start, actions) -> float:
    """Final MSE of the GP map after ``actions`` from ``start``, sensing fresh cells only (a blocked
    move stays): the environment's rule, written again here as the tests' independent replay."""
    gp = IncrementalGP(grid.coords(), gp_config, max_obs=len(actions) + 1)
    cell, seen = start, {start}
    gp.observe(grid.index(start), truth[start])
    for a in actions:
        cell, _ = grid.move(cell, a)
        if cell not in seen:
            seen.add(cell)
            gp.observe(grid.index(cell), truth[cell])
    return final_metrics(gp.mean, gp.var, truth, grid.free_mask())[0]


def exhaustive(grid: Grid, gp_config: GPConfig, truth, start, budget: int) -> float:
    """The least final MSE over every path the beam may take (a fresh cell wherever one is next)."""
    best = np.inf

    def walk(cell, seen, acts):
        nonlocal best
        if len(acts) == budget:
            best = min(best, path_mse(grid, gp_config, truth, start, acts))
            return
        moves = [(a, grid.move(cell, a)[0]) for a in range(4)]
        fresh = [(a, t) for a, t in moves if t not in seen]
        for a, t in fresh or moves:
            walk(t, seen | {t}, acts + [a])

    walk(start, {start}, [])
    return best


@pytest.mark.parametrize("mode", ["fit", "fixed"])
@pytest.mark.parametrize("obstacle", [None, Obstacle(1, 2, 2, 1)])
def test_a_wide_beam_finds_the_exhaustive_optimum(mode, obstacle):
    grid = Grid(5, obstacle)
    cfg = GPConfig(mode=mode, length_scale=1.5)
    truth = bump(grid, (3.2, 2.6), 1.2) * grid.free_mask()
    start, budget = (0, 0), 6
    want = exhaustive(grid, cfg, truth, start, budget)
    got, acts = po.beam_search(grid, cfg, truth, start, budget, width=10_000)
    assert len(acts) == budget
    assert got == pytest.approx(want, rel=1e-12, abs=1e-15)
    assert path_mse(grid, cfg, truth, start, acts) == pytest.approx(got, rel=1e-12)
    # a narrow beam is a heuristic: never better than the optimum, here worse than the wide one or equal
    narrow, _ = po.beam_search(grid, cfg, truth, start, budget, width=1)
    assert narrow >= want - 1e-15


def test_the_beam_beats_one_step_greedy_on_the_map_it_scores():
    """On a field whose plume is far from the start, the kept states reach it: the best of 32 is at
    least as good as the best of 1, and strictly better on this field."""
    grid = Grid(8)
    cfg = GPConfig()
    truth = bump(grid, (6.0, 5.0), 1.0)
    w1, _ = po.beam_search(grid, cfg, truth, (0, 0), 12, width=1)
    w32, _ = po.beam_search(grid, cfg, truth, (0, 0), 12, width=32)
    assert w32 < w1


def test_copy_is_independent_and_equal_to_a_fresh_gp():
    grid = Grid(6)
    cfg = GPConfig()
    truth = bump(grid, (2.0, 3.0), 1.5)
    cells = [(0, 0), (0, 1), (1, 1), (2, 1), (2, 2)]
    parent = IncrementalGP(grid.coords(), cfg, max_obs=10)
    for c in cells[:3]:
        parent.observe(grid.index(c), truth[c])
    before = (parent.mean.copy(), parent.var.copy(), parent.lml.copy(), parent.count)
    child = parent.copy()
    for c in cells[3:]:
        child.observe(grid.index(c), truth[c])
    fresh = IncrementalGP(grid.coords(), cfg, max_obs=10)
    for c in cells:
        fresh.observe(grid.index(c), truth[c])
    np.testing.assert_allclose(child.mean_c, fresh.mean_c, rtol=0, atol=1e-12)
    np.testing.assert_allclose(child.var_c, fresh.var_c, rtol=0, atol=1e-12)
    np.testing.assert_allclose(child.lml, fresh.lml, rtol=1e-12)
    np.testing.assert_array_equal(parent.mean, before[0])
    np.testing.assert_array_equal(parent.var, before[1])
    np.testing.assert_array_equal(parent.lml, before[2])
    assert parent.count == before[3] == 3 and parent.observed == [grid.index(c) for c in cells[:3]]


def test_oracle_episodes_replays_its_path_in_the_environment():
    """The oracle's MSE per episode is GDMEnv's own metric for the path, on gdm-eval's field of (seed, k)."""
    out = po.oracle_episodes("obstacle", "neutral", 2, 0, width=4)
    cfg = EnvConfig(obstacle=True)
    env = GDMEnv(cfg, "neutral")
    for k in range(2):
        env.reset(seed=(0, k))
        np.testing.assert_array_equal(out["fields"][k], env.truth.ravel())
        m, acts = po.beam_search(env.grid, cfg.gp, env.truth, env.cell, cfg.budget, 4)
        assert len(acts) == cfg.budget
        # the beam's own score, the reported MSE and the tests' independent replay of its path agree
        replay = path_mse(env.grid, cfg.gp, env.truth, env.cell, acts)
        assert out["mse"][k] == pytest.approx(m, rel=1e-9) and replay == pytest.approx(m, rel=1e-9)
        cells, cell = {env.cell}, env.cell
        for a in acts:
            cell = env.grid.move(cell, a)[0]
            cells.add(cell)
        assert out["unique_cells"][k] == len(cells)
    np.testing.assert_allclose(out["fields"], po.batched_fields("obstacle", "neutral", 2, 0), rtol=1e-12, atol=1e-12)


def _lso():
    spec = importlib.util.spec_from_file_location("length_scale_oracle", ROOT / "scripts" / "length_scale_oracle.py")
    lso = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(lso)
    return lso


def test_length_scale_maps_pick_the_type_best_column_and_each_episodes_best():
    lso = _lso()
    by_ell = np.array([[1.0, 2.0, 4.0], [3.0, 0.5, 0.2], [2.0, 1.0, 3.0]])  # column sums 6, 3.5, 7.2
    fit = np.array([2.0, 0.5, 3.0])
    m = lso.maps_of(fit, by_ell, np.array([2, 0, 1]))
    np.testing.assert_array_equal(m["fit"], fit)
    np.testing.assert_array_equal(m["loo"], [4.0, 3.0, 1.0])
    np.testing.assert_array_equal(m["type"], by_ell[:, 1])  # the column of least mean
    np.testing.assert_array_equal(m["episode"], [1.0, 0.2, 1.0])


def test_evaluate_shows_each_batch_and_the_metric_is_the_fitted_candidates():
    """evaluate's on_batch sees every finished batch in order; each candidate length scale's MSE is
    scikit-learn's map from the episode's visited cells, and gdm-eval's per-episode MSE is the
    candidate of highest likelihood by scikit-learn."""
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel

    from train.baselines import RandomPolicy
    from train.evaluate import evaluate

    gp = GPConfig()
    by, best = [], []

    def read(env):
        by.append(env.candidate_mse().numpy())
        best.append(env.best().numpy())
        X, free = env.grid.coords(), env.free.numpy()
        for b in range(env.B):  # the oracle, from the cells the episode visited
            seen, truth = env.visited[b].numpy(), env.truth[b].numpy()
            fits = [GaussianProcessRegressor(ConstantKernel(gp.beta**2, "fixed") * RBF(ell, "fixed"), alpha=gp.noise,
                                             optimizer=None).fit(X[seen], truth[seen]) for ell in gp.length_scales()]
            want = [np.mean(((f.predict(X) - truth) ** 2)[free]) for f in fits]
            np.testing.assert_allclose(by[-1][b], want, rtol=1e-6, atol=1e-9)
            assert best[-1][b] == int(np.argmax([f.log_marginal_likelihood_value_ for f in fits]))

    r = evaluate(RandomPolicy(0), EnvConfig(), "neutral", 6, seed=0, batch_size=4, progress=False, on_batch=read)
    assert [len(x) for x in by] == [4, 2]  # every batch, in order (the last one short)
    by, best = np.concatenate(by), np.concatenate(best)
    np.testing.assert_array_equal(r.per_episode["mse"], by[np.arange(6), best])


@pytest.mark.parametrize("args, says", [(["--env", "moon"], "unknown --env 'moon'"),
                                        (["nowhere"], "no nowhere/results.json"),
                                        (["--episodes", "1"], "--episodes must be >= 2")])
@pytest.mark.parametrize("script", ["path_oracle.py", "length_scale_oracle.py"])
def test_bad_arguments_are_one_line(script, args, says):
    import subprocess
    import sys

    p = subprocess.run([sys.executable, str(ROOT / "scripts" / script), *args], capture_output=True, text=True,
                       timeout=120, cwd=ROOT)
    assert p.returncode == 1 and says in p.stderr and "Traceback" not in p.stderr, p.stderr


def test_leave_one_out_errors_equal_refitting_without_each_sample():
    """The closed form (R&W Eq. 5.12) against n refits, each predicting the sample left out."""
    lso = _lso()
    from gdm_edge.gp import se_kernel

    grid = Grid(6)
    X = grid.coords()
    rng = np.random.default_rng(3)
    idx = rng.choice(len(X), size=9, replace=False)
    y = rng.normal(size=9)
    ells, noise = (1.0, 2.5), 1e-3
    K = np.stack([se_kernel(X, X, ell) for ell in ells])
    got = lso.loo_errors(K, noise, idx, y)
    for c, ell in enumerate(ells):
        r = []
        for i in range(9):
            keep = np.delete(np.arange(9), i)
            Kk = se_kernel(X[idx[keep]], X[idx[keep]], ell) + noise * np.eye(8)
            r.append(y[i] - se_kernel(X[idx[[i]]], X[idx[keep]], ell) @ np.linalg.solve(Kk, y[keep]))
        assert got[c] == pytest.approx(np.mean(np.square(r)), rel=1e-8)


def test_loo_choice_reads_each_finished_episodes_samples():
    """One choice per episode of a batch, the candidate of least LOO error on that episode's cells."""
    from train.baselines import RandomPolicy
    from train.evaluate import evaluate

    lso = _lso()
    seen = []

    def grab(env):
        seen.append((lso.loo_choice(env), env.visited.numpy().copy(), env.truth.numpy().copy(), env.K.numpy()))

    r = evaluate(RandomPolicy(0), EnvConfig(), "very_unstable", 5, seed=0, batch_size=3, progress=False, on_batch=grab)
    assert [len(s[0]) for s in seen] == [3, 2] and len(r.per_episode["mse"]) == 5
    choice, vis, truth, K = seen[1]
    for b in range(2):
        e = lso.loo_errors(K, GPConfig().noise, np.flatnonzero(vis[b]), truth[b, vis[b]])
        assert choice[b] == int(np.argmin(e)) and np.isfinite(e).all()
