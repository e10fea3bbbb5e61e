"""Dynamics: the random walk with drift of eq. (8) and the velocity model of eqs. (11)-(12).

The velocity model keeps a fixed-size history of each tracked joint's velocity relative to its
parent and refits, every frame inside the scan, a per-axis 2-term least-squares
autoregression; no Python loop runs per frame.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int, PRNGKeyArray


class VelocityState(NamedTuple):
    """What the velocity model carries from frame to frame.

    Attributes:
        previous: (K, 3) joint estimates at the previous frame, mm.
        history: (H, K, 3) relative velocities, newest first, mm per frame.
        count: number of velocities recorded so far (saturates at H).
        mean: (K, 3) predicted relative velocity for the next frame.
        surprise: (K, 3, 3) running mean (exponential, `SURPRISE_RATE` per frame) of the outer
            products of the prediction's residuals: how far each joint's relative motion has
            recently strayed from what the model predicted, mm^2 per frame.
    """

    previous: Float[Array, "joints 3"]
    history: Float[Array, "history joints 3"]
    count: Int[Array, ""]
    mean: Float[Array, "joints 3"]
    surprise: Float[Array, "joints 3 3"]


# The residuals' running mean forgets at this rate per frame (a memory of about 5 frames).
SURPRISE_RATE = 0.2


def propagate(
    key: PRNGKeyArray,
    particles: Float[Array, "particles 3"],
    mean: Float[Array, "particles 3"] | Float[Array, " 3"],
    scale_tril: Float[Array, "3 3"],
) -> Float[Array, "particles 3"]:
    """Eq. (8): x_t = x_{t-1} + v, v ~ N(mean, L L^T), for every particle at once."""
    noise = jax.random.normal(key, particles.shape, particles.dtype)
    return particles + mean + noise @ scale_tril.T


def init_velocity(estimates: Float[Array, "joints 3"], history: int) -> VelocityState:
    """Velocity zero at t = 0, eq. (11)."""
    zeros = jnp.zeros_like(estimates)
    return VelocityState(
        previous=estimates,
        history=jnp.zeros((history, *estimates.shape), estimates.dtype),
        count=jnp.zeros((), jnp.int32),
        mean=zeros,
        surprise=jnp.zeros((*estimates.shape, 3), estimates.dtype),
    )


def relative_velocity(
    velocity: Float[Array, "joints 3"], parents: tuple[int, ...]
) -> Float[Array, "joints 3"]:
    """Each joint's velocity minus its parent's (a chain root keeps its own)."""
    parent_velocity = [velocity[p] if p >= 0 else jnp.zeros_like(velocity[0]) for p in parents]
    return velocity - jnp.stack(parent_velocity)


def fit_ar2(
    history: Float[Array, "history joints 3"],
    count: Int[Array, ""],
    ridge: float,
    max_root: float = 1.0,
) -> Float[Array, "joints 3 2"]:
    """Per joint and axis, least-squares coefficients a of r_s ~ a1 r_{s-1} + a2 r_{s-2}, eq. (12).

    The fit is ridge-regularised towards constant velocity (a = (1, 0)), with a strength
    relative to the data's own scale, so a short or motionless history (an ill-conditioned
    2x2 system) falls back smoothly to eq. (11)'s finite differences; then it is clipped to
    roots of modulus <= `max_root` (`stabilise_ar2`).
    """
    target = history[:-2]
    lag1, lag2 = history[1:-1], history[2:]
    # Pair s (newest first) is usable when r_{s-2} has been recorded: s + 2 < count.
    valid = (jnp.arange(target.shape[0]) + 2 < count).astype(history.dtype)[:, None, None]
    s11 = jnp.sum(valid * lag1 * lag1, 0)
    s12 = jnp.sum(valid * lag1 * lag2, 0)
    s22 = jnp.sum(valid * lag2 * lag2, 0)
    b1 = jnp.sum(valid * lag1 * target, 0)
    b2 = jnp.sum(valid * lag2 * target, 0)
    lam = ridge * (0.5 * (s11 + s22) + 1.0)  # +1 mm^2: a motionless joint keeps the prior
    a11, a22 = s11 + lam, s22 + lam
    b1 = b1 + lam  # prior a0 = (1, 0)
    det = a11 * a22 - s12 * s12
    coef = jnp.stack([(a22 * b1 - s12 * b2) / det, (a11 * b2 - s12 * b1) / det], -1)
    return stabilise_ar2(coef, max_root)


def stabilise_ar2(coef: Float[Array, "... 2"], max_root: float) -> Float[Array, "... 2"]:
    """Clip AR(2) coefficients so both roots of z^2 - a1 z - a2 have modulus <= max_root.

    With b = (a1 / rho, a2 / rho^2) the roots lie in the disc of radius rho iff b is in the
    stability triangle |b1| <= 1 - b2, -1 <= b2 <= 1. An unstable fit to noisy estimates would
    otherwise make the predicted velocity grow geometrically; constant velocity (1, 0) becomes
    the slightly damped (rho, 0).
    """
    b2 = jnp.clip(coef[..., 1] / max_root**2, -1.0, 1.0)
    b1 = jnp.clip(coef[..., 0] / max_root, -(1.0 - b2), 1.0 - b2)
    return jnp.stack([b1 * max_root, b2 * max_root**2], -1)


def predict_relative(
    history: Float[Array, "history joints 3"],
    count: Int[Array, ""],
    *,
    model: str,
    ridge: float,
    max_root: float,
    max_speed: float,
) -> Float[Array, "joints 3"]:
    """Predicted relative velocity for the next frame, eqs. (11)-(12)."""
    newest = history[0]
    if model == "none":
        return jnp.zeros_like(newest)
    if model == "constant":
        pred = newest
    else:
        coef = fit_ar2(history, count, ridge, max_root)
        ar = coef[..., 0] * history[0] + coef[..., 1] * history[1]
        # t = 1, 2: finite differences (eq. 11); from t = 3 on, the fitted AR(2) (eq. 12).
        pred = jnp.where(count >= 3, ar, newest)
        pred = jnp.where(jnp.isfinite(pred), pred, newest)
    pred = jnp.where(count >= 1, pred, 0.0)
    norm = jnp.linalg.norm(pred, axis=-1, keepdims=True)
    return pred * jnp.minimum(1.0, max_speed / jnp.maximum(norm, 1e-6))


def update_velocity(
    state: VelocityState,
    estimates: Float[Array, "joints 3"],
    parents: tuple[int, ...],
    *,
    model: str,
    ridge: float,
    max_root: float,
    max_speed: float,
) -> VelocityState:
    """Record this frame's estimates and predict the next relative velocities."""
    velocity = estimates - state.previous
    rel = relative_velocity(velocity, parents)
    history = jnp.concatenate([rel[None], state.history[:-1]], 0)
    count = jnp.minimum(state.count + 1, history.shape[0])
    mean = predict_relative(
        history, count, model=model, ridge=ridge, max_root=max_root, max_speed=max_speed
    )
    residual = rel - state.mean
    outer = residual[:, :, None] * residual[:, None, :]
    surprise = (1.0 - SURPRISE_RATE) * state.surprise + SURPRISE_RATE * outer
    return VelocityState(
        previous=estimates, history=history, count=count, mean=mean, surprise=surprise
    )
