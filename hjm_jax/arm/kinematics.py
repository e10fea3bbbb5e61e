"""The bone-length constraint: the sphere around the parent joint, eq. (9)."""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Float

# Degenerate sphere projections (a particle at the centre) go along this axis.
_FALLBACK = (0.0, 0.0, -1.0)


def _direction(d: Float[Array, " 3"]) -> tuple[Float[Array, " 3"], Float[Array, ""]]:
    """`d` (or `_FALLBACK` where it is degenerate) and its inverse length: their product is
    a unit vector, safe at d = 0 for values and gradients alike."""
    norm2 = jnp.sum(d * d)
    safe = norm2 > 1e-12
    d = jnp.where(safe, d, jnp.asarray(_FALLBACK, d.dtype))
    # Double `where`: the gradient of rsqrt must not see the degenerate norm either.
    return d, jnp.where(safe, lax.rsqrt(jnp.where(safe, norm2, 1.0)), 1.0)


def sphere_project(
    point: Float[Array, " 3"], centre: Float[Array, " 3"], radius: Float[Array, ""]
) -> Float[Array, " 3"]:
    """Sphere projection, eq. (9): move `point` radially onto the sphere around `centre`.

    Safe at the degenerate point: a point at the centre goes to `centre + radius * (0, 0, -1)`.
    """
    d, inv_norm = _direction(point - centre)
    return centre + d * (radius * inv_norm)
