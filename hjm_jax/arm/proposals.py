"""How a joint's particles are drawn around their prediction (`Proposal`).

Eq. (8)'s noise, shaped by the recent motion (`motion_tril`); with several views a share of
wide draws (the dynamics are that mixture, drawn from itself: no weight correction); and a
share drawn from the image (ICONDENSATION, `hjm_jax.arm.seeding`), or where the sequence
has keypoints from the joint's detection (`keypoint_mixture`), corrected by each particle's
log(prior / proposal) under the whole mixture.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray, UInt32

from hjm_jax.arm import seeding
from hjm_jax.data.calibration import Camera
from hjm_jax.settings import Proposal


def motion_tril(
    proposal: Proposal,
    base: Float[Array, "3 3"],
    relative_mean: Float[Array, " 3"],
    surprise: Float[Array, "3 3"],
    rotation: Float[Array, "3 3"],
    one_view: bool,
) -> Float[Array, "3 3"]:
    """Square root of a joint's proposal covariance this frame, before the recovery's
    spread: eq. (8)'s (`base`, a square root), plus with `shape="motion"` the velocity
    model's running covariance of recent residuals (`surprise`) and a spread along the
    predicted relative velocity, their part along the first view's ray (`rotation`'s third
    row) shrunk with one view, capped at `motion_max` mm std per axis."""
    if proposal.shape == "fixed":
        return base
    mean = relative_mean
    motion = proposal.motion_gain * surprise + proposal.motion_along**2 * (
        mean[:, None] * mean[None, :]
    )
    if one_view:
        shrink = jnp.asarray([1.0, 1.0, proposal.motion_depth], jnp.float32)
        in_camera = rotation @ motion @ rotation.T * shrink[:, None] * shrink[None, :]
        motion = rotation.T @ in_camera @ rotation
    cap = 3.0 * proposal.motion_max**2
    motion = motion * jnp.minimum(1.0, cap / jnp.maximum(jnp.trace(motion), 1e-6))
    cov = base @ base.T + motion + 1e-3 * jnp.eye(3, dtype=jnp.float32)
    return jnp.linalg.cholesky(cov)


def image_mixture(
    key: PRNGKeyArray,
    proposal: Proposal,
    bins: int,
    camera: Camera,
    frame: UInt32[Array, "height width"],
    reference: Float[Array, " cells"],
    sphere: tuple[Float[Array, " 3"], Float[Array, ""]],
    x: Float[Array, "particles 3"],
    means: Float[Array, "particles 3"],
    tril: Float[Array, "3 3"],
    wide: float,
) -> tuple[Float[Array, "particles 3"], Float[Array, " particles"]]:
    """The last `image_fraction` of the particles `x` (drawn from the dynamics around
    `means`, with a share `wide` of them wide) replaced by draws where this view looks like
    `reference` on the joint's bone sphere, and every particle's log(prior / proposal) under
    the mixture. Where no cell of the window can be drawn, `x` unchanged and zeros."""
    centre, radius = sphere
    num = int(round(proposal.image_fraction * x.shape[0]))
    win = seeding.window(proposal, bins, camera, frame, reference, centre, radius)
    drawn = seeding.draw(jax.random.fold_in(key, 1), camera, win, centre, radius, num)
    usable = jnp.any(jnp.isfinite(win.log_prob))
    mixed = jnp.concatenate([x[: x.shape[0] - num], drawn], axis=0)
    log_g = seeding.log_density(camera, win, centre, mixed)
    share = proposal.image_fraction
    log_ratio = _log_ratio(proposal, mixed, means, sphere, tril, wide, share, log_g)
    return _unless_unusable(usable, x, mixed, log_ratio)


def _log_ratio(proposal, mixed, means, sphere, tril, wide, share, log_g, tail=(0.0, 0.0)):
    """log(prior / proposal) of points drawn from the mixture of the dynamics (with its
    share `wide` of wide draws) and, for a share `share`, a density `log_g`. `tail`: (share,
    std mm) of a wide component of the prior that no particle is drawn from."""
    centre, radius = sphere
    log_p = seeding.log_dynamics_density(mixed, means, centre, radius, tril)
    if wide > 0:
        wide_tril = proposal.wide_std * jnp.eye(3, dtype=mixed.dtype)
        log_w = seeding.log_dynamics_density(mixed, means, centre, radius, wide_tril)
        log_p = jnp.logaddexp(jnp.log1p(-wide) + log_p, jnp.log(wide) + log_w)
    log_drawn = log_p
    if tail[0] > 0:
        tail_tril = tail[1] * jnp.eye(3, dtype=mixed.dtype)
        log_t = seeding.log_dynamics_density(mixed, means, centre, radius, tail_tril)
        log_p = jnp.logaddexp(jnp.log1p(-tail[0]) + log_p, jnp.log(tail[0]) + log_t)
    return _against_mixture(log_p, log_drawn, log_g, share)


def _against_mixture(log_p, log_drawn, log_g, share):
    """log(p / q) for q the mixture of the dynamics' draws (density `log_drawn`) and, for a
    share `share`, a density g."""
    return log_p - jnp.logaddexp(jnp.log1p(-share) + log_drawn, jnp.log(share) + log_g)


def _unless_unusable(usable, x, mixed, log_ratio):
    """The mixture's particles and log-ratios, or `x` unchanged and zeros where the draw
    could not be made."""
    zeros = jnp.zeros(x.shape[0], x.dtype)
    return jnp.where(usable, mixed, x), jnp.where(usable, log_ratio, zeros)


def keypoint_mixture(
    key: PRNGKeyArray,
    proposal: Proposal,
    camera: Camera,
    detection: Float[Array, " 3"],
    std_px: Float[Array, ""],
    sphere: tuple[Float[Array, " 3"], Float[Array, ""]],
    x: Float[Array, "particles 3"],
    means: Float[Array, "particles 3"],
    tril: Float[Array, "3 3"],
    wide: float,
    tail: tuple[float, float] = (0.0, 0.0),
) -> tuple[Float[Array, "particles 3"], Float[Array, " particles"]]:
    """The last `keypoint_fraction` of the particles `x` replaced by draws where the
    keypoint `detection` [u, v, conf] of one view says the joint is, on its bone sphere
    (`seeding.keypoint_draw`), and every particle's log(prior / proposal) under the mixture
    (the prior with its undrawn `tail`, `_log_ratio`). Where the joint is not detected, `x`
    unchanged and zeros."""
    centre, radius = sphere
    num = int(round(proposal.keypoint_fraction * x.shape[0]))
    uv = detection[:2]
    drawn = seeding.keypoint_draw(
        jax.random.fold_in(key, 3), camera, uv, std_px, centre, radius, num
    )
    mixed = jnp.concatenate([x[: x.shape[0] - num], drawn], axis=0)
    log_g = seeding.keypoint_log_density(camera, uv, std_px, centre, mixed)
    share = proposal.keypoint_fraction
    log_ratio = _log_ratio(proposal, mixed, means, sphere, tril, wide, share, log_g, tail)
    usable = detection[2] > 0
    return _unless_unusable(usable, x, mixed, log_ratio)
