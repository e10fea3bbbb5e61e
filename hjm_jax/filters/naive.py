"""The naive filter: the standard particle filter over the joint state of the K tracked joints.

Each of its N^K particles is a whole-arm hypothesis, propagated jointly (every joint moves with
its own parent), weighted by the product of its limbs' likelihoods and resampled jointly: the
seed's Table 2 baseline, cost O(N^K). It uses the model's kernels unchanged.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hjm_jax.filters.base import (
    ChainModel,
    Filter,
    FilterState,
    JointContext,
    StepInfo,
    best_of,
    initial_state,
    lost_at,
    observed,
    resample_particles,
    reweight,
    trusted_weights,
    update_spread,
)
from hjm_jax.filters.recovery import Recovery


def make_naive_filter(
    model: ChainModel,
    *,
    num_particles: int,
    resampler: str = "systematic",
    resample_threshold: float = 1.0,
    recovery: Recovery | None = None,
) -> Filter:
    """Build the naive filter with `num_particles` whole-chain particles (N^K for the seed)."""
    parents = model.parents
    num_joints = len(parents)
    recovery = recovery or Recovery()

    def init(key, estimates):
        del key
        particles = jnp.broadcast_to(estimates[None], (num_particles, *estimates.shape))
        log_weights = jnp.full((num_particles,), -jnp.log(float(num_particles)), estimates.dtype)
        return initial_state(particles, log_weights, estimates, model.init_state(estimates))

    def step(key, state, obs):
        resample_key, *propose_keys = jax.random.split(key, num_joints + 1)
        obs = observed(model, state.model_state, obs)
        prev, base = resample_particles(
            resample_key,
            state.particles,
            state.log_weights,
            resampler=resampler,
            threshold=resample_threshold,
        )
        joints = []
        for j, parent in enumerate(parents):
            parent_prev = prev[:, parent] if parent >= 0 else None
            parent_now = joints[parent] if parent >= 0 else None
            ctx = JointContext(j, state.estimates, parent_prev, parent_now, state.model_state, obs)
            x = model.predict(ctx, prev[:, j])
            joints.append(model.perturb(propose_keys[j], ctx, x, state.spread[j]))
        x = jnp.stack(joints, axis=1)
        scored = model.score_chain(x, state.model_state, obs)
        ll, (top_ll, top_sim) = best_of(scored)
        logw, log_ev, ess = reweight(base, ll)
        # One particle set: the whole arm is lost or found together.
        lost_all = lost_at(scored, logw, model.lost_similarity)
        logw = trusted_weights(lost_all, base, logw)
        lost = jnp.full((num_joints,), lost_all)
        current, refined = state.estimates, []
        for j in range(num_joints):
            ctx = JointContext(j, current, None, None, state.model_state, obs)
            est, moved = model.refine(ctx, model.estimate(ctx, logw, x[:, j]))
            current = current.at[j].set(est)
            refined.append(moved)
        spread, lost_run = update_spread(state.spread, state.lost_run, lost, recovery)
        new_state = FilterState(
            particles=x,
            log_weights=logw,
            estimates=current,
            model_state=model.update_state(state.model_state, current, lost, obs),
            spread=spread,
            lost_run=lost_run,
        )
        every = lambda v: jnp.full((num_joints,), v)  # noqa: E731
        info = StepInfo(
            ess=every(ess),
            log_evidence=every(log_ev),
            max_log_likelihood=every(top_ll),
            similarity=every(top_sim),
            lost=lost,
            refined=jnp.stack(refined),
        )
        return new_state, info

    return Filter(init, step)
