"""The HJM filter: one particle set per joint, filtered top-down given the parent, eqs. (3)-(10).

Cost per frame is O(K N): joint i's N particles are scored given its parent's estimate only.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from hjm_jax.filters.base import (
    ChainModel,
    Cloud,
    Filter,
    FilterState,
    JointContext,
    Scored,
    StepInfo,
    best_of,
    initial_state,
    lost_at,
    observed,
    resample_particles,
    reweight,
    tempering_exponent,
    trusted_weights,
    update_spread,
)
from hjm_jax.filters.recovery import Recovery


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
    keep_clouds: bool = False,
) -> Filter:
    """Build the HJM filter over `model`'s chain with `num_particles` per joint.

    The joints run top-down in one loop whose body compiles once (the joint index traced);
    each frame they are resampled, propagated, weighted, estimated and refined one after
    another, so a child sees its parent's estimate of the same frame (eq. 3).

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
        return initial_state(particles, log_weights, estimates, model.init_state(estimates))

    def _anneal(ctx, x, base, correction, spread, layer_keys):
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
            shrunk = spread * jnp.power(layer_shrink, layer.astype(x.dtype))
            moved = model.perturb(move_key, ctx, moved, shrunk)
            first = layer == 0
            x = jnp.where(first, x, moved)
            base = jnp.where(first, base, uniform)
            correction = jnp.where(first, correction, 0.0)
            scored = model.score(ctx, x)
            return x, base, scored, correction

        n = x.shape[0]
        blank = Scored(jnp.zeros(n, x.dtype), jnp.zeros(n, x.dtype))
        return lax.fori_loop(0, layers, body, (x, base, blank, correction))

    parent_of = jnp.asarray([max(p, 0) for p in parents], jnp.int32)
    is_root = jnp.asarray([p < 0 for p in parents])

    def joint(j, key, state, current, obs):
        """Joint j's update this frame (j traced: the loop body compiles once for all joints)."""
        resample_key, propose_key = jax.random.split(key)
        x, base = resample_particles(
            resample_key,
            state.particles[j],
            state.log_weights[j],
            resampler=resampler,
            threshold=resample_threshold,
        )
        root = is_root[j]
        # A root's parent terms are zeros (and `root` tells the model which joints are roots).
        parent_prev = jnp.where(root, 0.0, jnp.broadcast_to(state.estimates[parent_of[j]], x.shape))
        parent_now = jnp.where(root, 0.0, jnp.broadcast_to(current[parent_of[j]], x.shape))
        ctx = JointContext(j, current, parent_prev, parent_now, state.model_state, obs, root)
        x = model.predict(ctx, x)
        # One layer keeps the seed's key stream: its tracks are unchanged by annealing's code.
        layer_keys = (
            [propose_key] if layers == 1 else jnp.asarray(jax.random.split(propose_key, layers))
        )
        x, correction = model.propose(layer_keys[0], ctx, x, state.spread[j])
        if layers == 1:
            scored = model.score(ctx, x)
        else:
            x, base, scored, correction = _anneal(
                ctx, x, base, correction, state.spread[j], layer_keys
            )
        ll, (top_ll, top_sim) = best_of(scored)
        logw, log_ev, ess_j = reweight(base, ll + correction)
        lost_j = lost_at(scored, logw, model.lost_similarity)
        logw = trusted_weights(lost_j, base, logw)
        est, moved = model.refine(ctx, model.estimate(ctx, logw, x))
        prior = model.prior(ctx, state.spread[j]) if keep_clouds else None
        return est, (x, logw, ess_j, log_ev, top_ll, top_sim, lost_j, moved, prior)

    def step(key, state, obs):
        keys = jax.random.split(key, num_joints)
        obs = observed(model, state.model_state, obs)

        # The joints top-down in a loop: `current` holds this frame's estimates above joint j,
        # the previous frame's from j on.
        def body(j, carry):
            current, outs = carry
            est, out = joint(j, keys[j], state, current, obs)
            outs = jax.tree.map(lambda acc, v: acc.at[j].set(v), outs, out)
            return current.at[j].set(est), outs

        dtype = state.estimates.dtype
        per_joint = lambda shape, dt=dtype: jnp.zeros((num_joints, *shape), dt)  # noqa: E731
        n = state.particles.shape[1]
        outs = (
            per_joint(state.particles.shape[1:]),
            per_joint((n,)),
            *(per_joint(()) for _ in range(4)),
            per_joint((), jnp.bool_),
            per_joint(()),
            None,
        )
        if keep_clouds:  # the priors' shapes, from the model itself
            j0 = JointContext(0, state.estimates, None, None, state.model_state, obs, True)
            shapes = jax.eval_shape(model.prior, j0, state.spread[0])
            outs = (*outs[:-1], jax.tree.map(lambda a: per_joint(a.shape, a.dtype), shapes))
        current, outs = lax.fori_loop(0, num_joints, body, (state.estimates, outs))
        x, logw, ess, log_ev, top_ll, top_sim, lost, moved, prior = outs
        spread, lost_run = update_spread(state.spread, state.lost_run, lost, recovery)
        new_state = FilterState(
            particles=x,
            log_weights=logw,
            estimates=current,
            model_state=model.update_state(state.model_state, current, lost, obs),
            spread=spread,
            lost_run=lost_run,
        )
        info = StepInfo(
            ess=ess,
            log_evidence=log_ev,
            max_log_likelihood=top_ll,
            similarity=top_sim,
            lost=lost,
            refined=moved,
            cloud=Cloud(x, logw, prior) if keep_clouds else None,
        )
        return new_state, info

    return Filter(init, step)
