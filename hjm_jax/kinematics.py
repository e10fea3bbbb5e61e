"""The arm as a kinematic chain: joint names, bone lengths and the bone-length sphere."""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax
import numpy as np
from jaxtyping import Array, Float

JOINTS = ("shoulder", "elbow", "wrist")
# Parent of each arm joint (the shoulder is the root).
PARENTS = (-1, 0, 1)
# Degenerate sphere projections (a particle at the centre) go along this axis.
_FALLBACK = (0.0, 0.0, -1.0)


def joint_names(arm: str = "right") -> tuple[str, str, str]:
    """`right_shoulder, right_elbow, right_wrist` (or `left_...`)."""
    return tuple(f"{arm}_{j}" for j in JOINTS)


def bone_lengths(pose: np.ndarray) -> np.ndarray:
    """(2,) upper-arm and forearm lengths (mm) of a (3, 3) pose."""
    pose = np.asarray(pose, np.float64)
    return np.linalg.norm(pose[1:] - pose[:-1], axis=-1)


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
