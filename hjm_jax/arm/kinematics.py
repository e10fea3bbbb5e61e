"""The bone-length constraint: the sphere around the parent joint, eq. (9)."""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Float

# Degenerate sphere projections (a particle at the centre) go along this axis.
_FALLBACK = (0.0, 0.0, -1.0)


def sphere_project(
    point: Float[Array, " 3"], centre: Float[Array, " 3"], radius: Float[Array, ""]
) -> Float[Array, " 3"]:
    """Sphere projection, eq. (9): move `point` radially onto the sphere around `centre`.

    Safe at the degenerate point: a point at the centre goes to `centre + radius * (0, 0, -1)`.
    """
    d = point - centre
    norm2 = jnp.sum(d * d)
    safe = norm2 > 1e-12
    d = jnp.where(safe, d, jnp.asarray(_FALLBACK, d.dtype))
    # Double `where`: the gradient of rsqrt must not see the degenerate norm either.
    inv_norm = jnp.where(safe, lax.rsqrt(jnp.where(safe, norm2, 1.0)), 1.0)
    return centre + d * (radius * inv_norm)


def tangent(
    point: Float[Array, " 3"], centre: Float[Array, " 3"], vector: Float[Array, " 3"]
) -> Float[Array, " 3"]:
    """`vector`'s part in the tangent plane at `point` of the sphere around `centre`."""
    d = point - centre
    norm2 = jnp.sum(d * d)
    safe = norm2 > 1e-12
    n = jnp.where(safe, d, jnp.asarray(_FALLBACK, d.dtype))
    inv_norm = jnp.where(safe, lax.rsqrt(jnp.where(safe, norm2, 1.0)), 1.0)
    n = n * inv_norm
    return vector - jnp.dot(vector, n) * n
