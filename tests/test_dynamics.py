"""Dynamics: eq. (8) statistically, and the velocity model of eqs. (11)-(12)."""

import jax
import jax.numpy as jnp
import numpy as np

from hjm_jax.arm.dynamics import (
    fit_ar2,
    init_velocity,
    predict_relative,
    propagate,
    relative_velocity,
    stabilise_ar2,
    update_velocity,
)


def test_propagate_mean_and_covariance():
    n = 20000
    L = jnp.array([[6.0, 0, 0], [1.0, 4.0, 0], [0.5, -1.0, 3.0]], jnp.float32)
    x0 = jnp.zeros((n, 3), jnp.float32)
    mu = jnp.array([1.0, -2.0, 3.0], jnp.float32)
    x = np.asarray(propagate(jax.random.PRNGKey(0), x0, mu, L), np.float64)
    cov = np.asarray(L @ L.T, np.float64)
    se_mean = np.sqrt(np.diag(cov) / n)
    assert np.all(np.abs(x.mean(0) - np.asarray(mu)) < 5 * se_mean)
    emp = np.cov(x.T)
    se_cov = np.sqrt((cov**2 + np.outer(np.diag(cov), np.diag(cov))) / n)
    assert np.all(np.abs(emp - cov) < 5 * se_cov)


def test_relative_velocity():
    v = jnp.array([[1.0, 2, 3], [4, 5, 6], [10, 10, 10]])
    np.testing.assert_allclose(
        np.asarray(relative_velocity(v, (-1, 0, 1))), [[1, 2, 3], [3, 3, 3], [6, 5, 4]]
    )


def test_velocity_zero_then_finite_differences():
    est = jnp.zeros((2, 3), jnp.float32)
    state = init_velocity(est, 8)
    np.testing.assert_array_equal(np.asarray(state.mean), 0.0)  # eq. (11), t = 0
    kw = dict(model="ar2", ridge=0.1, max_root=1.0, max_speed=80.0)
    step1 = jnp.array([[1.0, 0, 0], [3.0, 1.0, 0]], jnp.float32)
    state = update_velocity(state, step1, (-1, 0), **kw)
    # t = 1: x_1 - x_0, relative to the parent for the child.
    np.testing.assert_allclose(np.asarray(state.mean), [[1, 0, 0], [2, 1, 0]], atol=1e-6)
    state = update_velocity(state, step1 * 3, (-1, 0), **kw)
    np.testing.assert_allclose(np.asarray(state.mean), [[2, 0, 0], [4, 2, 0]], atol=1e-6)


def test_ar2_fit_recovers_a_stable_process():
    rng = np.random.default_rng(0)
    a1, a2 = 1.2, -0.5  # complex roots of modulus 0.71: a damped oscillation
    r = np.zeros(40)
    r[:2] = [100.0, 90.0]
    for s in range(2, 40):
        r[s] = a1 * r[s - 1] + a2 * r[s - 2] + rng.normal(0, 0.01)
    hist = np.zeros((32, 1, 3))
    hist[:, 0, :] = r[::-1][:32, None] * np.array([1.0, 0.5, 2.0])
    coef = np.asarray(fit_ar2(jnp.asarray(hist, jnp.float32), jnp.int32(32), ridge=1e-6))
    np.testing.assert_allclose(coef[0, :, 0], a1, atol=0.02)
    np.testing.assert_allclose(coef[0, :, 1], a2, atol=0.02)


def test_ar2_fit_matches_least_squares_loop():
    rng = np.random.default_rng(1)
    hist = rng.normal(0, 5, (16, 2, 3))
    coef = np.asarray(fit_ar2(jnp.asarray(hist, jnp.float32), jnp.int32(12), ridge=0.0))
    for j in range(2):
        for ax in range(3):
            pairs = [s for s in range(16 - 2) if s + 2 < 12]
            Z = np.array([(hist[s + 1, j, ax], hist[s + 2, j, ax]) for s in pairs])
            y = np.array([hist[s, j, ax] for s in pairs])
            sol = np.linalg.lstsq(Z, y, rcond=None)[0]
            np.testing.assert_allclose(coef[j, ax], sol, atol=1e-4)


def test_stabilise_bounds_roots():
    rng = np.random.default_rng(2)
    coef = rng.uniform(-3, 3, (500, 2))
    out = np.asarray(stabilise_ar2(jnp.asarray(coef, jnp.float32), 0.95), np.float64)
    for (a1, a2), (c1, c2) in zip(out, coef, strict=True):
        roots = np.roots([1.0, -a1, -a2])
        assert np.abs(roots).max() <= 0.95 + 1e-4
        if np.abs(np.roots([1.0, -c1, -c2])).max() < 0.949 and abs(c1) / 0.95 < 1 - c2 / 0.95**2:
            np.testing.assert_allclose([a1, a2], [c1, c2], atol=1e-5)  # inside: unchanged


def test_ill_conditioned_fit_is_guarded():
    hist = jnp.zeros((16, 1, 3), jnp.float32)  # a motionless joint
    coef = np.asarray(fit_ar2(hist, jnp.int32(16), ridge=0.1))
    assert np.all(np.isfinite(coef))
    np.testing.assert_allclose(coef[..., 0], 1.0, atol=1e-6)  # falls back to constant velocity
    pred = predict_relative(
        hist.at[0].set(1e6), jnp.int32(16), model="ar2", ridge=0.1, max_root=1.0, max_speed=80.0
    )
    assert np.all(np.isfinite(np.asarray(pred)))
    assert float(jnp.linalg.norm(pred[0])) <= 80.0 + 1e-3


def test_update_in_scan_fixed_history():
    est = jnp.zeros((1, 3), jnp.float32)
    state = init_velocity(est, 8)
    xs = jnp.cumsum(jnp.ones((50, 1, 3), jnp.float32) * 2.0, axis=0)

    def body(s, x):
        s = update_velocity(s, x, (-1,), model="ar2", ridge=0.1, max_root=1.0, max_speed=80.0)
        return s, s.mean

    state, means = jax.lax.scan(body, state, xs)
    assert state.history.shape == (8, 1, 3)
    # Constant velocity 2 mm/frame is predicted exactly.
    np.testing.assert_allclose(np.asarray(means[-1]), 2.0, atol=1e-4)
