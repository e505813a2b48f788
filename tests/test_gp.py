"""The incremental GP against scikit-learn's GaussianProcessRegressor (the oracle)."""

import numpy as np
import pytest
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel

from gdm_edge.gp import GPConfig, IncrementalGP, se_kernel
from gdm_edge.grid import Grid


def _random_observations(rng, grid, k):
    idx = rng.choice(grid.n_cells, size=k, replace=False)
    y = rng.normal(2.0, 3.0, size=k)
    return idx, y


def _sk(X, y, ell, beta, noise):
    kern = ConstantKernel(beta**2, "fixed") * RBF(ell, "fixed")
    return GaussianProcessRegressor(kern, alpha=noise, optimizer=None).fit(X, y)


@pytest.mark.parametrize("ell,beta", [(2.0, 1.0), (1.0, 1.0), (3.0, 1.7)])
def test_posterior_equals_sklearn_after_77_observations(ell, beta):
    grid = Grid(16)
    X = grid.coords()
    rng = np.random.default_rng(0)
    idx, y = _random_observations(rng, grid, 77)
    gp = IncrementalGP(X, GPConfig(mode="fixed", length_scale=ell, beta=beta, noise=1e-4), max_obs=78)
    for i, v in zip(idx, y):
        gp.observe(i, v)
    sk = _sk(X[idx], y, ell, beta, 1e-4)
    mean, std = sk.predict(X, return_std=True)
    np.testing.assert_allclose(gp.mean, mean, atol=1e-8, rtol=0)
    np.testing.assert_allclose(gp.var, std**2, atol=1e-8, rtol=0)
    _, cov = sk.predict(X, return_cov=True)
    np.testing.assert_allclose(gp.covariance(), cov, atol=1e-8, rtol=0)
    # the chain rule of one-step predictive densities gives the exact marginal likelihood; with
    # l = 3 and noise 1e-4 the kernel matrix is ill-conditioned and the LML is ~ -5.8e5, so the
    # two Cholesky orders agree to ~1e-11 relative, not to 1e-6 absolute
    assert gp.log_marginal_likelihood == pytest.approx(sk.log_marginal_likelihood_value_, rel=1e-10, abs=1e-6)


def test_fit_picks_the_max_marginal_likelihood_candidate():
    grid = Grid(16)
    X = grid.coords()
    cands = (0.7, 1.0, 1.5, 2.0, 3.0, 5.0)
    rng = np.random.default_rng(3)
    for trial in range(4):
        # data drawn from a GP with a known length scale, so the optimum differs by trial
        true_ell = [1.0, 3.0, 1.5, 5.0][trial]
        K = ConstantKernel(1.0) * RBF(true_ell)
        f = rng.multivariate_normal(np.zeros(grid.n_cells), K(X) + 1e-8 * np.eye(grid.n_cells))
        idx = rng.choice(grid.n_cells, 60, replace=False)
        gp = IncrementalGP(X, GPConfig(mode="fit", candidates=cands, noise=1e-4), max_obs=60)
        for i in idx:
            gp.observe(i, f[i])
        brute = [_sk(X[idx], f[idx], c, 1.0, 1e-4).log_marginal_likelihood_value_ for c in cands]
        np.testing.assert_allclose(gp.lml, brute, atol=1e-5)
        assert gp.length_scale == cands[int(np.argmax(brute))]
        assert np.allclose(gp.mean, _sk(X[idx], f[idx], gp.length_scale, 1.0, 1e-4).predict(X), atol=1e-8)


def test_fit_at_the_least_noise_the_config_takes_still_equals_sklearn():
    """β²/noise of 1e16 (noise 1e-16, accepted until 2026-12-22) rounded the one-step variance below the
    noise: the long length scales' likelihoods went to -inf and 'fit' picked ℓ = 3 where the exact
    optimum is 6. At the bound the config keeps (1e-12·β²), 160 samples still match the oracle."""
    from gdm_edge.errors import ConfigError
    from gdm_edge.gp import MIN_NOISE_TO_BETA2

    grid = Grid(16)
    X = grid.coords()
    idx = np.random.default_rng(0).choice(grid.n_cells, 160, replace=False)
    y = np.sin(X[idx, 0] / 3) + np.cos(X[idx, 1] / 4)
    cands = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    noise = MIN_NOISE_TO_BETA2
    gp = IncrementalGP(X, GPConfig(mode="fit", candidates=cands, noise=noise), max_obs=160)
    for i, v in zip(idx, y):
        gp.observe(i, v)
    brute = [_sk(X[idx], y, c, 1.0, noise).log_marginal_likelihood_value_ for c in cands]
    np.testing.assert_allclose(gp.lml, brute, rtol=1e-5)
    assert gp.length_scale == cands[int(np.argmax(brute))] == 6.0
    with pytest.raises(ConfigError, match="gp.noise"):
        GPConfig(mode="fit", candidates=cands, noise=noise / 10)


def test_fixed_hyperparameters_make_variance_independent_of_data():
    """Why 'fit' matters: with a fixed kernel the posterior variance ignores the measured values."""
    grid = Grid(8)
    a = IncrementalGP(grid.coords(), GPConfig(mode="fixed"))
    b = IncrementalGP(grid.coords(), GPConfig(mode="fixed"))
    for i in [0, 1, 9, 17]:
        a.observe(i, 0.0)
        b.observe(i, 10.0 * i)
    np.testing.assert_array_equal(a.var, b.var)
    c = IncrementalGP(grid.coords(), GPConfig(mode="fit"))
    d = IncrementalGP(grid.coords(), GPConfig(mode="fit"))
    for i, (y1, y2) in zip([0, 1, 2, 3, 9, 17, 25], zip([0, 5, 0, 5, 0, 5, 0], [1, 1.1, 1.2, 1.3, 1.2, 1.1, 1.0])):
        c.observe(i, y1)
        d.observe(i, y2)
    assert c.length_scale != d.length_scale
    assert not np.allclose(c.var, d.var)


def test_a_large_grid_keeps_only_the_observed_cells_kernel_rows_and_still_equals_sklearn():
    """gdm-map on a 64 x 64 grid in mode 'fit' kept an n x n kernel per candidate: 6 x 4096² floats,
    805 MB (and 13 s of exponentials) for a flight of 78 samples. The prior's rows are now made for
    the cells observed, so what the GP holds is O(C · k · n); the posterior is the oracle's."""
    grid = Grid(64)
    X = grid.coords()
    rng = np.random.default_rng(4)
    idx, y = _random_observations(rng, grid, 78)
    cfg = GPConfig()  # 'fit' over the six default candidates
    gp = IncrementalGP(X, cfg, max_obs=78)
    for i, v in zip(idx, y):
        gp.observe(i, v)
    C, n, k = len(cfg.candidates), grid.n_cells, 78
    held = sum(a.nbytes for a in vars(gp).values() if isinstance(a, np.ndarray))
    held += sum(r.nbytes for r in gp._rows.values())
    assert held <= 8 * (2 * C * k * n + 4 * C * n + C * k) and held < 8 * n * n  # less than ONE kernel
    for i in idx[:5]:  # the rows of Eq. 2's n x n kernel, bit for bit
        np.testing.assert_array_equal(gp.kernel_rows(int(i)), np.concatenate(
            [se_kernel(X[i : i + 1], X, c, cfg.beta) for c in cfg.candidates]))
    ell = gp.length_scale
    sub = rng.choice(n, 500, replace=False)  # the oracle's prediction at 500 of the 4096 cells
    mean, std = _sk(X[idx], y, ell, cfg.beta, cfg.noise).predict(X[sub], return_std=True)
    np.testing.assert_allclose(gp.mean[sub], mean, atol=1e-8, rtol=0)
    np.testing.assert_allclose(gp.var[sub], std**2, atol=1e-8, rtol=0)
    brute = [_sk(X[idx], y, c, cfg.beta, cfg.noise).log_marginal_likelihood_value_ for c in cfg.candidates]
    np.testing.assert_allclose(gp.lml, brute, rtol=1e-8)
    with pytest.raises(ValueError):  # the shared rows are read-only: a planner's copy cannot corrupt them
        gp.kernel_rows(int(idx[0]))[0, 0] = 0.0
