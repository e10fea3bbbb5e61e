"""Resamplers: unbiased counts over many keys (within Monte-Carlo error), ranges, shapes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hjm_jax.filters.resampling import RESAMPLERS

NUM_KEYS = 4000


@pytest.mark.parametrize("name", sorted(RESAMPLERS))
@pytest.mark.parametrize("num_samples", [10, 37])
def test_unbiased_counts(name, num_samples):
    rng = np.random.default_rng(0)
    w = rng.gamma(0.7, size=12)
    w = jnp.asarray(w / w.sum(), jnp.float32)
    fn = RESAMPLERS[name]
    keys = jax.random.split(jax.random.PRNGKey(1), NUM_KEYS)
    idx = jax.jit(jax.vmap(lambda k: fn(k, w, num_samples)))(keys)
    assert idx.shape == (NUM_KEYS, num_samples) and idx.dtype == jnp.int32
    counts = np.stack([np.bincount(i, minlength=12) for i in np.asarray(idx)])
    mean = counts.mean(0)
    se = counts.std(0, ddof=1) / np.sqrt(NUM_KEYS)
    expected = num_samples * np.asarray(w, np.float64)
    # Systematic and stratified counts of a weight can have zero variance (always floor or
    # ceil of N w); allow float32 slack there.
    tol = 5 * se + 1e-3 * num_samples
    assert np.all(np.abs(mean - expected) <= tol), (mean, expected, se)


def test_low_variance_schemes_beat_multinomial():
    w = jnp.asarray(np.full(8, 1 / 8), jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(2), 500)
    var = {}
    for name, fn in RESAMPLERS.items():
        idx = np.asarray(jax.vmap(lambda k, fn=fn: fn(k, w, 8))(keys))
        var[name] = np.stack([np.bincount(i, minlength=8) for i in idx]).var(0).mean()
    assert var["systematic"] == 0.0  # uniform weights: every particle exactly once
    assert var["stratified"] < var["multinomial"]


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from(sorted(RESAMPLERS)))
def test_indices_in_range_and_skip_zero_weights(seed, name):
    rng = np.random.default_rng(seed)
    w = rng.uniform(0, 1, 16) * (rng.uniform(0, 1, 16) > 0.4)
    w[rng.integers(16)] += 0.1
    w = w / w.sum()
    idx = np.asarray(_resample(name, jax.random.PRNGKey(seed), jnp.asarray(w, jnp.float32)))
    assert idx.shape == (16,)
    assert idx.min() >= 0 and idx.max() < 16
    assert np.all(w[idx] > 0)


_JITTED = {name: jax.jit(lambda k, w, fn=fn: fn(k, w, 16)) for name, fn in RESAMPLERS.items()}


def _resample(name, key, w):
    return _JITTED[name](key, w)


@pytest.mark.parametrize("name", sorted(RESAMPLERS))
def test_a_total_short_of_one_is_scaled_not_cut(name):
    """Positions are scaled by the last cumulative weight (the guard against float32 sums
    short of 1): weights summing to 0.5 resample exactly as the same weights normalised,
    where unscaled positions would pile every draw above 0.5 onto the last particle."""
    rng = np.random.default_rng(3)
    w = rng.gamma(0.7, size=20)
    w = jnp.asarray(w / w.sum(), jnp.float32)
    key = jax.random.PRNGKey(7)
    fn = RESAMPLERS[name]
    np.testing.assert_array_equal(np.asarray(fn(key, w * 0.5, 64)), np.asarray(fn(key, w, 64)))
