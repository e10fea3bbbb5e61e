"""Resamplers: `resample(key, weights, num_samples) -> indices`, static shapes.

`weights` are normalised (they sum to 1). Each resampler is unbiased: the expected number
of copies of particle i is `num_samples * weights[i]`.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int, PRNGKeyArray


def _sorted_uniforms_to_indices(
    weights: Float[Array, " particles"], u: Float[Array, " samples"]
) -> Int[Array, " samples"]:
    cdf = jnp.cumsum(weights)
    # Guard against the last cumulative sum falling short of 1 in float32. For the HJM
    # filter's few hundred particles, comparing every position with every cumulative weight
    # is one fused vector op; the default binary search is a sequential loop that cost
    # ~0.1 ms per call on a CPU. Large sets (the naive filter's N^K) sort instead.
    method = "compare_all" if weights.shape[0] * u.shape[0] <= 1 << 20 else "sort"
    idx = jnp.searchsorted(cdf, u * cdf[-1], side="right", method=method)
    return jnp.clip(idx, 0, weights.shape[0] - 1).astype(jnp.int32)


def systematic(
    key: PRNGKeyArray, weights: Float[Array, " particles"], num_samples: int
) -> Int[Array, " samples"]:
    """One uniform offset, evenly spaced positions: the lowest-variance classic."""
    u = jax.random.uniform(key, (), weights.dtype) + jnp.arange(num_samples, dtype=weights.dtype)
    return _sorted_uniforms_to_indices(weights, u / num_samples)


def stratified(
    key: PRNGKeyArray, weights: Float[Array, " particles"], num_samples: int
) -> Int[Array, " samples"]:
    """One uniform in each of `num_samples` equal strata."""
    u = jax.random.uniform(key, (num_samples,), weights.dtype) + jnp.arange(
        num_samples, dtype=weights.dtype
    )
    return _sorted_uniforms_to_indices(weights, u / num_samples)


def multinomial(
    key: PRNGKeyArray, weights: Float[Array, " particles"], num_samples: int
) -> Int[Array, " samples"]:
    """Independent draws from the categorical distribution of `weights`."""
    u = jnp.sort(jax.random.uniform(key, (num_samples,), weights.dtype))
    return _sorted_uniforms_to_indices(weights, u)


RESAMPLERS: dict[str, Callable] = {
    "systematic": systematic,
    "stratified": stratified,
    "multinomial": multinomial,
}
