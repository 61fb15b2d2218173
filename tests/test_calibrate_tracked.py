"""The tracked-data calibration's fits recover a known bias and log-sigma (training/calibrate_tracked.py)."""

import numpy as np
import pytest

from training.calibrate_tracked import TARGET, design, fit_bias, fit_log_linear


def test_bias_and_log_sigma_are_recovered_from_synthetic_errors():
    rng = np.random.default_rng(0)
    n = 4000
    cov = np.column_stack([np.ones(n), rng.normal(size=n), rng.uniform(-1, 1, n)])
    sigma = np.exp(rng.normal(-3, 0.5, n))
    b, c = np.array([0.02, -0.01, 0.03]), np.array([0.8, -0.4, 0.3])
    err = cov @ b + sigma * np.exp(cov @ c) * rng.normal(size=n)
    b_hat = fit_bias(err, sigma, cov)
    np.testing.assert_allclose(b_hat, b, atol=0.004)
    c_hat = fit_log_linear(err - cov @ b_hat, sigma, cov)
    np.testing.assert_allclose(c_hat, c, atol=0.05)  # Gaussian errors: the coverage shift is small
    s = sigma * np.exp(cov @ c_hat)
    assert np.mean(np.abs(err - cov @ b_hat) <= s) == pytest.approx(TARGET, abs=0.002)


def test_the_median_regression_ignores_a_few_failures():
    rng = np.random.default_rng(1)
    n = 400
    cov = np.ones((n, 1))
    err = 0.05 + 0.01 * rng.normal(size=n)
    err[:40] = 5.0  # 10 % of the draws fail far off
    assert fit_bias(err, np.full(n, 0.01), cov)[0] == pytest.approx(0.05, abs=0.005)


def test_the_draws_are_reproducible_and_inside_the_prior_protocol():
    from tpm_torch.prior import LearnedPrior

    protocol = LearnedPrior.load("kv").protocol
    for i in range(20):
        a, b = design(i), design(i)
        assert a["params"] == b["params"] and a["snr"] == b["snr"]
        assert protocol.check(a["acquisition"]) == []
