"""Gradient refinement of a joint's estimate (`Refinement`): optax on the soft likelihood.

The soft histogram makes a joint's factor differentiable in its 3D position; normalised
gradient steps (unit length, then SGD with a decaying rate, so steps are in mm whatever
the likelihood's scale) climb it, back on the bone-length sphere after every step.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax
from jax import lax
from jaxtyping import Array, Float

from hjm_jax.arm.kinematics import sphere_project
from hjm_jax.settings import Refinement


def refine(
    refinement: Refinement,
    log_likelihood: Callable[[Float[Array, " 3"]], Float[Array, ""]],
    start: Float[Array, " 3"],
    sphere: tuple[Float[Array, " 3"], Float[Array, ""]] | None,
) -> tuple[Float[Array, " 3"], Float[Array, ""]]:
    """`refinement.steps` normalised gradient-ascent steps of `log_likelihood` from `start`,
    projected onto `sphere` (centre, radius; None: free) after each; the best point met,
    `start` included, so the soft likelihood never falls. Returns it and how far it moved
    (mm)."""
    if refinement.steps == 0:
        return start, jnp.zeros((), start.dtype)

    def loss(point):
        return -log_likelihood(point)

    optimiser = optax.chain(
        optax.stateless(_unit_length),
        optax.sgd(optax.exponential_decay(refinement.first_step, 1, refinement.decay)),
    )

    def step(_, carry):
        point, opt_state, best, best_loss = carry
        value, grad = jax.value_and_grad(loss)(point)
        better = value < best_loss
        best = jnp.where(better, point, best)
        best_loss = jnp.where(better, value, best_loss)
        grad = jnp.where(jnp.isfinite(grad), grad, 0.0)
        updates, opt_state = optimiser.update(grad, opt_state, point)
        point = optax.apply_updates(point, updates)
        if sphere is not None:
            point = sphere_project(point, *sphere)
        return point, opt_state, best, best_loss

    init = (start, optimiser.init(start), start, jnp.asarray(jnp.inf, start.dtype))
    last, _, best, best_loss = lax.fori_loop(0, refinement.steps, step, init)
    out = jnp.where(loss(last) < best_loss, last, best)
    return out, jnp.linalg.norm(out - start)


def _unit_length(updates, params=None):
    """A gradient scaled to unit length (zero stays zero): the optimiser's steps are then
    in mm, whatever the likelihood's scale."""
    del params
    norm = optax.tree.norm(updates)
    return jax.tree.map(lambda g: g / jnp.maximum(norm, 1e-12), updates)
