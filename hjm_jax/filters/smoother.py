"""The backward pass: forward filtering, backward smoothing over the HJM filter's particles.

The forward pass gives, per frame t and joint j, weighted particles {d_t^i, w_t^i} in the
joint's own coordinates (its position less its parent's estimate of the same frame, a chain
root's less its anchor) and the prior they were drawn from (`Prior`). The marginal smoother
(Doucet, Godsill & Andrieu 2000; Kitagawa 1996) reweights them with the frames after t:

    w~_t^i = w_t^i sum_k w~_{t+1}^k f(d_{t+1}^k | d_t^i) / sum_l w_t^l f(d_{t+1}^k | d_t^l),

O(N^2) per joint and frame, all pairs at once. Joints are reweighted independently in their
own coordinates and composed top-down: a child's smoothed point, where the forward pass's
coordinates put it, is put onto the bone-length sphere about its parent's smoothed estimate,
so the bone lengths hold. (The child's weights are those it earned given its parent's
forward estimate: the backward pass does not score the images again.)

The pass runs backwards in chunks of frames (`backward_chunk`, one `lax.scan` each), the
frame after a chunk carried into it, so device memory is one chunk's whatever the length;
the forward pass's particles wait on the host (N (D + 1) floats per joint and frame).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Bool, Float

from hjm_jax.filters.base import Cloud, Prior, effective_sample_size, shape_of


class Later(NamedTuple):
    """What the frame after a chunk hands back into it: every joint's particles in its own
    coordinates, their smoothed log-weights, and the prior they were drawn from."""

    offsets: Float[Array, "joints particles dim"]
    log_weights: Float[Array, "joints particles"]
    prior: Prior


def transition_log_density(
    prior: Prior, later: Float[Array, "n dim"], earlier: Float[Array, "m dim"]
) -> Float[Array, "n m"]:
    """log f(later_k | earlier_i) for every pair under `prior`'s Gaussian mixture.

    Per component, with u = L^-1 later and v = L^-1 (gain earlier + mean), the squared
    Mahalanobis distance |u - v|^2 = |u|^2 + |v|^2 - 2 u.v: one matrix product for all
    pairs."""
    dim = later.shape[-1]
    centres = prior.gain * earlier + prior.mean

    def component(tril, log_fraction):
        u = jax.scipy.linalg.solve_triangular(tril, later.T, lower=True).T
        v = jax.scipy.linalg.solve_triangular(tril, centres.T, lower=True).T
        squared = jnp.sum(u * u, -1)[:, None] + jnp.sum(v * v, -1)[None, :] - 2.0 * u @ v.T
        log_det = jnp.sum(jnp.log(jnp.abs(jnp.diagonal(tril))))
        norm = log_fraction - log_det - 0.5 * dim * jnp.log(2.0 * jnp.pi)
        return norm - 0.5 * jnp.maximum(squared, 0.0)

    # The components in turn (a handful, static): a vmap over them measured ten times slower.
    total = component(prior.trils[0], prior.log_fractions[0])
    for c in range(1, prior.trils.shape[0]):
        total = jnp.logaddexp(total, component(prior.trils[c], prior.log_fractions[c]))
    return total


def backward_weights(
    log_weights: Float[Array, " m"],
    offsets: Float[Array, "m dim"],
    later: Later,
) -> Float[Array, " m"]:
    """One joint's smoothed log-weights at t from its filter's at t and the smoothed cloud
    at t + 1 (`later`, this joint's entries): the marginal smoother's recursion, in log
    space."""
    log_f = transition_log_density(later.prior, later.offsets, offsets)  # (n, m)
    # log sum_l w_t^l f(d_{t+1}^k | d_t^l), per later particle k.
    predictive = jax.nn.logsumexp(log_weights[None, :] + log_f, axis=1)
    ratio = later.log_weights - predictive  # (n,)
    smoothed = log_weights + jax.nn.logsumexp(ratio[:, None] + log_f, axis=0)
    return smoothed - jax.nn.logsumexp(smoothed)


def origins_of(
    estimates: Float[Array, "joints dim"], parents: tuple[int, ...], centres
) -> Float[Array, "joints dim"]:
    """Where each joint's own coordinates start: its parent's forward estimate of the same
    frame, a chain root's centre."""
    return jnp.stack([estimates[p] if p >= 0 else centres[j] for j, p in enumerate(parents)])


def compose(
    points: Float[Array, "joints dim"],
    origins: Float[Array, "joints dim"],
    parents: tuple[int, ...],
    centres: Float[Array, "joints dim"],
    radii: Float[Array, " joints"],
) -> Float[Array, "joints dim"]:
    """Positions from each joint's smoothed point in its own coordinates, top-down: the point
    where the forward pass's coordinates put it (`origins` + point), and where the radius is
    positive, onto the sphere about its parent's smoothed position (a root's centre) through
    it. The images constrained the joint where it is, so a parent's correction turns the bone
    towards it rather than carrying it along."""
    out = []
    for j, p in enumerate(parents):
        target = origins[j] + points[j]
        anchor = out[p] if p >= 0 else centres[j]
        d = target - anchor
        on_sphere = anchor + radii[j] * d / jnp.maximum(jnp.linalg.norm(d), 1e-9)
        out.append(jnp.where(radii[j] > 0, on_sphere, target))
    return jnp.stack(out)


def backward_chunk(
    later: Later,
    clouds: Cloud,
    estimates: Float[Array, "frames joints dim"],
    valid: Bool[Array, " frames"],
    centres: Float[Array, "joints dim"],
    radii: Float[Array, " joints"],
    *,
    parents: tuple[int, ...],
    point: Callable[[Array, Array], Array],
) -> tuple[Later, tuple[Float[Array, "frames joints dim"], Float[Array, "frames joints"]]]:
    """Smooth a chunk of frames, last first, given the smoothed frame after it (`later`).

    `clouds` and `estimates` are the forward pass's, frames on the leading axis; frames with
    `valid` False (padding after the last frame) pass `later` through. Returns the smoothed
    frame before the chunk's first, and per frame the smoothed estimates (composed top-down
    from `point(log_weights, offsets)` per joint) and effective sample sizes.
    """

    def frame(later, inputs):
        cloud, est, ok = inputs
        origins = origins_of(est, parents, centres)
        offsets = cloud.particles - origins[:, None, :]
        logw = jax.vmap(backward_weights)(cloud.log_weights, offsets, later)
        now = Later(offsets, logw, cloud.prior)
        now = jax.tree.map(lambda a, b: jnp.where(ok, a, b), now, later)
        return now, summary(now, origins, parents, centres, radii, point)

    return lax.scan(frame, later, (clouds, estimates, valid), reverse=True)


def last_frame(
    cloud: Cloud,
    estimates: Float[Array, "joints dim"],
    centres: Float[Array, "joints dim"],
    radii: Float[Array, " joints"],
    *,
    parents: tuple[int, ...],
    point: Callable[[Array, Array], Array],
) -> tuple[Later, tuple[Float[Array, "joints dim"], Float[Array, " joints"]]]:
    """The last frame as the backward pass starts from it (its filter weights are already
    its smoothed ones), and its estimates and effective sample sizes."""
    origins = origins_of(estimates, parents, centres)
    now = Later(cloud.particles - origins[:, None, :], cloud.log_weights, cloud.prior)
    return now, summary(now, origins, parents, centres, radii, point)


def summary(now: Later, origins, parents, centres, radii, point):
    """A smoothed frame's estimates (composed top-down) and effective sample sizes."""
    points = jax.vmap(point)(now.log_weights, now.offsets)
    ess = jax.vmap(effective_sample_size)(now.log_weights)
    return compose(points, origins, parents, centres, radii), ess


@functools.cache
def programs(
    parents: tuple[int, ...],
    point: Callable[[Array, Array], Array],
    last_options: tuple[tuple[str, Any], ...] = (),
):
    """The jitted (last frame, chunk) programs for a chain and a point estimator, the last
    frame's compiled with XLA's `last_options` (it runs once a sequence)."""
    static = dict(parents=parents, point=point)
    return (
        jax.jit(functools.partial(last_frame, **static), compiler_options=dict(last_options)),
        jax.jit(functools.partial(backward_chunk, **static)),
    )


def compile_ahead(
    frame: Cloud,
    *,
    parents: tuple[int, ...],
    point: Callable[[Array, Array], Array],
    chunk: int = 64,
    last_options: tuple[tuple[str, Any], ...] = (),
) -> None:
    """Compile `smooth_track`'s two programs for clouds each of whose frames has the shapes
    of `frame` (a Cloud of `jax.ShapeDtypeStruct`s, one frame), so that its calls find them
    compiled: what a host thread may do while the forward pass runs (XLA releases the GIL)."""
    start, run = programs(tuple(parents), point, last_options)
    joints, dim = frame.particles.shape[0], frame.particles.shape[-1]
    f32 = jnp.float32
    points = jax.ShapeDtypeStruct((joints, dim), f32)
    radii = jax.ShapeDtypeStruct((joints,), f32)
    first = start.trace(frame, points, points, radii)
    first.lower().compile()
    later = jax.tree.map(shape_of, first.out_info[0])
    part = jax.tree.map(lambda a: jax.ShapeDtypeStruct((chunk, *a.shape), a.dtype), frame)
    estimates = jax.ShapeDtypeStruct((chunk, joints, dim), f32)
    valid = jax.ShapeDtypeStruct((chunk,), jnp.bool_)
    run.trace(later, part, estimates, valid, points, radii).lower().compile()


def smooth_track(
    clouds: Cloud,
    estimates: np.ndarray,
    *,
    parents: tuple[int, ...],
    centres,
    radii,
    point: Callable[[Array, Array], Array],
    chunk: int = 64,
    last_options: tuple[tuple[str, Any], ...] = (),
) -> tuple[np.ndarray, np.ndarray]:
    """The backward pass over a whole forward track held on the host: `clouds` (T, ...) and
    `estimates` (T, K, D) frame by frame, the chain's `centres` and `radii`
    (`ChainModel.anchors`), and a point estimator `point(log_weights, particles)` (a
    module-level function: the programs are compiled once per chain and estimator), and
    the last frame's program's XLA options (`programs`).

    Returns smoothed estimates (T, K, D) and effective sample sizes (T, K); the last
    frame's are the filter's own. Chunks of `chunk` frames go to the device one at a time,
    last first.
    """
    start, run = programs(tuple(parents), point, last_options)
    centres = jnp.asarray(centres, jnp.float32)
    radii = jnp.asarray(radii, jnp.float32)
    num = estimates.shape[0]
    last = jax.tree.map(lambda a: a[-1], clouds)
    later, (est, ess) = start(last, estimates[-1], centres, radii)
    out = [(np.asarray(est)[None], np.asarray(ess)[None])]
    end = num - 1
    while end > 0:
        begin = max(0, end - chunk)
        n = end - begin
        # Real frames first, padding (copies of the chunk's last) after: the scan runs
        # backwards, so the padding passes through before the real frames start.
        index = np.minimum(np.arange(begin, begin + chunk), end - 1)
        valid = np.arange(chunk) < n
        part = jax.tree.map(lambda a, index=index: a[index], clouds)
        later, (est, ess) = run(later, part, estimates[index], valid, centres, radii)
        out.append((np.asarray(est)[:n], np.asarray(ess)[:n]))
        end = begin
    ordered = out[:0:-1] + out[:1]
    return (
        np.concatenate([e for e, _ in ordered]),
        np.concatenate([s for _, s in ordered]),
    )
