"""The naive filter: the standard particle filter over the joint state of the K tracked joints.

Each of its N^K particles is a whole-arm hypothesis, propagated jointly (every joint moves with
its own parent), weighted by the product of its limbs' likelihoods and resampled jointly: the
seed's Table 2 baseline, cost O(N^K). It uses the model's kernels unchanged.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .base import (
    ChainModel,
    Filter,
    FilterState,
    Recovery,
    StepInfo,
    initial_state,
    resample_particles,
    reweight,
    safe_log_likelihood,
    trusted_weights,
    update_spread,
    weighted_mean,
)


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
            joints.append(
                model.propose(
                    propose_keys[j],
                    j,
                    prev[:, j],
                    parent_prev,
                    parent_now,
                    state.dynamics,
                    state.spread[j],
                )
            )
        x = jnp.stack(joints, axis=1)
        ll = safe_log_likelihood(model.joint_log_likelihood(x, state.dynamics, obs))
        logw, log_ev, ess = reweight(base, ll)
        best = jnp.max(ll)
        # One particle set: the whole arm is lost or found together.
        lost_all = best < model.joint_lost_below
        logw = trusted_weights(lost_all, base, logw)
        lost = jnp.full((num_joints,), lost_all)
        means = weighted_mean(logw, x)
        estimates = []
        for j, parent in enumerate(parents):
            estimates.append(
                model.estimate(j, means[j], estimates[parent] if parent >= 0 else None)
            )
        estimates = jnp.stack(estimates)
        spread, lost_run = update_spread(state.spread, state.lost_run, lost, recovery)
        new_state = FilterState(
            particles=x,
            log_weights=logw,
            estimates=estimates,
            dynamics=model.update_dynamics(state.dynamics, estimates, lost),
            spread=spread,
            lost_run=lost_run,
        )
        info = StepInfo(
            ess=jnp.full((num_joints,), ess),
            log_evidence=jnp.full((num_joints,), log_ev),
            max_log_likelihood=jnp.full((num_joints,), best),
            lost=lost,
        )
        return new_state, info

    return Filter(init, step)
