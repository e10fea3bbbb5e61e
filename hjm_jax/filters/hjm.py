"""The HJM filter: one particle set per joint, filtered top-down given the parent, eqs. (3)-(10).

Cost per frame is O(K N): joint i's N particles are scored given its parent's estimate only.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from hjm_jax.filters.base import (
    ChainModel,
    Filter,
    FilterState,
    Scored,
    StepInfo,
    best_of,
    initial_state,
    resample_particles,
    reweight,
    tempering_exponent,
    trusted_weights,
    update_spread,
)
from hjm_jax.settings import Recovery


def make_hjm_filter(
    model: ChainModel,
    *,
    num_particles: int,
    resampler: str = "systematic",
    resample_threshold: float = 1.0,
    recovery: Recovery | None = None,
    layers: int = 1,
    layer_shrink: float = 0.5,
    layer_ess: float = 0.5,
) -> Filter:
    """Build the HJM filter over `model`'s chain with `num_particles` per joint.

    The joints are unrolled at trace time, top-down; each frame they are resampled,
    propagated, weighted, estimated and refined one after another, so a child sees its
    parent's estimate of the same frame (eq. 3).

    With `layers` > 1 each joint's search is annealed (Deutscher et al.'s annealed particle
    filter): after the proposal, `layers - 1` rounds weight the particles by a softened
    likelihood p^beta (beta the largest keeping an ESS of `layer_ess` N, as adaptive
    tempering chooses it), resample them and perturb them again with noise shrunk by
    `layer_shrink` per round; the last round weights by p itself.

    """
    parents = model.parents
    num_joints = len(parents)
    recovery = recovery or Recovery()

    def init(key, estimates):
        del key  # every particle starts at the given pose
        particles = jnp.broadcast_to(
            estimates[:, None, :], (num_joints, num_particles, estimates.shape[-1])
        )
        log_weights = jnp.full(
            (num_joints, num_particles), -jnp.log(float(num_particles)), estimates.dtype
        )
        return initial_state(particles, log_weights, estimates, model.init_dynamics(estimates))

    def _anneal(j, x, base, correction, parent_now, current, state, obs, layer_keys):
        """Score, then `layers - 1` annealed layers (soften, resample, perturb with less
        noise, score again), as one loop whose body holds the factor once (it compiles
        once): on the first pass the move is skipped."""

        def body(layer, carry):
            x, base, scored, correction = carry
            select_key, move_key = jax.random.split(layer_keys[layer])
            beta = tempering_exponent(scored.log_likelihood, layer_ess)
            soft, _, _ = reweight(base, beta * scored.log_likelihood + correction)
            moved, uniform = resample_particles(
                select_key, x, soft, resampler=resampler, threshold=float("inf")
            )
            spread = state.spread[j] * jnp.power(layer_shrink, layer.astype(x.dtype))
            moved = model.perturb(move_key, j, moved, parent_now, spread, state.dynamics)
            first = layer == 0
            x = jnp.where(first, x, moved)
            base = jnp.where(first, base, uniform)
            correction = jnp.where(first, correction, 0.0)
            scored = model.score(j, x, current, state.dynamics, obs)
            return x, base, scored, correction

        n = x.shape[0]
        blank = Scored(jnp.zeros(n, x.dtype), jnp.zeros(n, x.dtype))
        return lax.fori_loop(0, layers, body, (x, base, blank, correction))

    def step(key, state, obs):
        keys = jax.random.split(key, num_joints)
        # This frame's estimates above joint j, the previous frame's from j on.
        current = state.estimates
        particles, log_weights = [], []
        ess, log_evidence, best_ll, best_sim, lost = [], [], [], [], []
        for j, parent in enumerate(parents):
            resample_key, propose_key = jax.random.split(keys[j])
            x, base = resample_particles(
                resample_key,
                state.particles[j],
                state.log_weights[j],
                resampler=resampler,
                threshold=resample_threshold,
            )
            if parent >= 0:
                parent_prev = jnp.broadcast_to(state.estimates[parent], x.shape)
                parent_now = jnp.broadcast_to(current[parent], x.shape)
            else:
                parent_prev = parent_now = None
            x = model.predict(j, x, parent_prev, parent_now, state.dynamics)
            # One layer keeps the seed's key stream: its tracks are unchanged by annealing's code.
            layer_keys = (
                [propose_key] if layers == 1 else jnp.asarray(jax.random.split(propose_key, layers))
            )
            x, correction = model.propose(
                layer_keys[0], j, x, parent_now, state.spread[j], current, state.dynamics, obs
            )
            if layers == 1:
                scored = model.score(j, x, current, state.dynamics, obs)
            else:
                x, base, scored, correction = _anneal(
                    j, x, base, correction, parent_now, current, state, obs, layer_keys
                )
            ll, (top_ll, top_sim), lost_j = best_of(scored, model.lost_similarity)
            logw, log_ev, ess_j = reweight(base, ll + correction)
            logw = trusted_weights(lost_j, base, logw)
            est = model.estimate(j, logw, x, current[parent] if parent >= 0 else None)
            est = model.refine(j, est, current, state.dynamics, obs)
            current = current.at[j].set(est)
            for out, value in zip(
                (particles, log_weights, ess, log_evidence, best_ll, best_sim, lost),
                (x, logw, ess_j, log_ev, top_ll, top_sim, lost_j),
                strict=True,
            ):
                out.append(value)
        lost = jnp.stack(lost)
        spread, lost_run = update_spread(state.spread, state.lost_run, lost, recovery)
        new_state = FilterState(
            particles=jnp.stack(particles),
            log_weights=jnp.stack(log_weights),
            estimates=current,
            dynamics=model.update_dynamics(state.dynamics, current, lost, obs),
            spread=spread,
            lost_run=lost_run,
        )
        info = StepInfo(
            ess=jnp.stack(ess),
            log_evidence=jnp.stack(log_evidence),
            max_log_likelihood=jnp.stack(best_ll),
            similarity=jnp.stack(best_sim),
            lost=lost,
        )
        return new_state, info

    return Filter(init, step)
