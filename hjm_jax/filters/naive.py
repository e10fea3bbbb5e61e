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
    StepInfo,
    best_of,
    initial_state,
    resample_particles,
    reweight,
    trusted_weights,
    update_spread,
)
from hjm_jax.settings import Recovery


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
        return initial_state(particles, log_weights, estimates, model.init_dynamics(estimates))

    def step(key, state, obs):
        resample_key, *propose_keys = jax.random.split(key, num_joints + 1)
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
            x = model.predict(j, prev[:, j], parent_prev, parent_now, state.dynamics)
            joints.append(
                model.perturb(propose_keys[j], j, x, parent_now, state.spread[j], state.dynamics)
            )
        x = jnp.stack(joints, axis=1)
        scored = model.score_chain(x, state.dynamics, obs)
        ll, (top_ll, top_sim), lost_all = best_of(scored, model.lost_similarity)
        logw, log_ev, ess = reweight(base, ll)
        # One particle set: the whole arm is lost or found together.
        logw = trusted_weights(lost_all, base, logw)
        lost = jnp.full((num_joints,), lost_all)
        current = state.estimates
        for j, parent in enumerate(parents):
            est = model.estimate(j, logw, x[:, j], current[parent] if parent >= 0 else None)
            current = current.at[j].set(model.refine(j, est, current, state.dynamics, obs))
        spread, lost_run = update_spread(state.spread, state.lost_run, lost, recovery)
        new_state = FilterState(
            particles=x,
            log_weights=logw,
            estimates=current,
            dynamics=model.update_dynamics(state.dynamics, current, lost, obs),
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
        )
        return new_state, info

    return Filter(init, step)
