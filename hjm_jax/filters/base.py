"""What both filters share: the chain-model interface, carried state, diagnostics, the scan.

A `ChainModel` is the swappable part (dynamics + likelihood) of a kinematic chain whose
tracked joints are listed top-down. The HJM filter asks it for one joint's factor at a time;
the naive filter asks it for the whole chain's likelihood. The arm model is one; a
linear-Gaussian toy in the tests is another, run through the same filters.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from hjm_jax.filters.recovery import Recovery
from hjm_jax.filters.resampling import RESAMPLERS

# Log-likelihoods are clipped to +-this, and NaN is read as the lowest value, so one broken
# particle (or a whole frame of them) can never turn the weights into NaN.
LOG_LIKELIHOOD_BOUND = 1e6


class Scored(NamedTuple):
    """A model's score of particles: log-likelihoods and, for diagnostics and the lost test,
    the similarity behind them (for the arm, the weighted mean Bhattacharyya coefficient of
    the factor's similarity terms)."""

    log_likelihood: Float[Array, " particles"]
    similarity: Float[Array, " particles"]


class JointContext(NamedTuple):
    """What the filter tells a model about joint j in this frame.

    The HJM filter runs its joints in one loop, so there `j` and `root` are traced scalars
    and a model whose joints differ in kind branches on `j` (`lax.switch`); the naive filter
    and direct callers may pass Python values.

    Attributes:
        j: the joint's index among the tracked joints (an int, or a traced int32 scalar).
        current: (K, D) this frame's estimates of the joints above j, the previous frame's
            of j and below.
        parent_prev, parent_now: (P, D) each particle's parent at the previous and this
            frame: None, or zeros, for a chain root.
        model_state: the model's carried state (`init_state`).
        obs: this frame's observation.
        root: whether j is a chain root (a bool or a traced one; True whenever the parents
            are None).
    """

    j: int | Int[Array, ""]
    current: Float[Array, "joints dim"]
    parent_prev: Float[Array, "particles dim"] | None
    parent_now: Float[Array, "particles dim"] | None
    model_state: Any
    obs: Any
    root: bool | Bool[Array, ""] = False


class Prior(NamedTuple):
    """The motion model a joint's particles were drawn from in one frame, in the coordinates
    the backward pass works in: a chain root's own position less its anchor (`ChainModel.
    anchors`), a child's position less its parent's estimate of the same frame. From d' at
    the previous frame, d ~ sum_c exp(log_fractions[c]) N(gain d' + mean, L_c L_c^T), with
    L_c = `trils[c]`; the forward weights are for this prior (a proposal that looks at the
    image corrects for it)."""

    gain: Float[Array, ""]
    mean: Float[Array, " dim"]
    trils: Float[Array, "components dim dim"]
    log_fractions: Float[Array, " components"]


class Cloud(NamedTuple):
    """One frame's weighted particles of every joint and the priors they were drawn from:
    what the backward pass (`hjm_jax.filters.smoother`) reads, kept when it is asked for."""

    particles: Float[Array, "joints particles dim"]
    log_weights: Float[Array, "joints particles"]
    prior: Prior  # each field with a leading joints axis


class ChainModel(Protocol):
    """Dynamics and likelihood of a chain of K tracked joints (D-dimensional states).

    Tracked joints are listed top-down; `parents[j]` is joint j's parent, -1 for a chain root.
    The HJM filter asks for one joint's kernels at a time, given a `JointContext`; the naive
    filter for the whole chain's likelihood. `x` is (P, D): particles of one joint.
    """

    parents: tuple[int, ...]
    lost_similarity: Float[Array, ""]  # a best similarity below this flags the joint lost

    def init_state(self, estimates: Float[Array, "joints dim"]) -> Any:
        """The model's carried state at frame 0 (its dynamics, and any appearance model)."""

    def update_state(self, model_state: Any, estimates: Array, lost: Array, obs: Any) -> Any:
        """The carried state after a frame, from its estimates (K, D), lost flags (K,) and
        the frame itself."""

    # Optional (`observed`): a model without it reads the frame as it is given.
    def observe(self, model_state: Any, obs: Any) -> Any:
        """The frame as the kernels read it, prepared once a frame from the carried state
        before any joint's (the arm model picks each view's person among its detections)."""

    def predict(self, ctx: JointContext, x) -> Float[Array, "particles dim"]:
        """Deterministic part of joint j's proposal: where each particle is expected to be."""

    def perturb(self, key: PRNGKeyArray, ctx: JointContext, x, spread) -> Array:
        """Random part of the proposal: noise scaled by `spread` (>= 1 widens it), then any
        constraint (the bone-length sphere). Annealed layers perturb again with less."""

    def propose(
        self, key: PRNGKeyArray, ctx: JointContext, means, spread
    ) -> tuple[Array, Float[Array, " particles"]]:
        """The first draw of joint j's particles around their predictions `means`, and each
        particle's log(prior / proposal) density ratio (zeros when the draw is `perturb`'s:
        a proposal that looks at the image must correct for it)."""

    def score(self, ctx: JointContext, x) -> Scored:
        """Joint j's factor given its parent, eqs. (4)-(6)."""

    def score_chain(self, x: Float[Array, "particles joints dim"], model_state, obs) -> Scored:
        """The whole chain's likelihood, for the naive filter."""

    def estimate(self, ctx: JointContext, log_weights: Float[Array, " particles"], x) -> Array:
        """Joint j's estimate from its weighted particles (eq. 10 is their weighted mean);
        `ctx.current` holds its parent's estimate of this frame."""

    def refine(self, ctx: JointContext, estimate) -> tuple[Array, Float[Array, ""]]:
        """A kernel after the estimate that sees the frame: the refined estimate and how far
        it moved (the estimate and 0 when off)."""

    # For the backward pass only (`hjm_jax.filters.smoother`); a model without them is
    # filtered forward only.

    def prior(self, ctx: JointContext, spread) -> Prior:
        """Joint j's motion model this frame, its noise scaled by `spread` (`Prior`)."""

    def anchors(self) -> tuple[Float[Array, "joints dim"], Float[Array, " joints"]]:
        """(centres, radii): a chain root's coordinates are its position less its centre;
        a joint of radius r > 0 lies on the sphere of radius r about its parent (a root:
        about its centre), and its smoothed estimate is put back onto it."""


def observed(model: ChainModel, model_state: Any, obs: Any) -> Any:
    """`model.observe(model_state, obs)`, or `obs` for a model without it."""
    observe = getattr(model, "observe", None)
    return obs if observe is None else observe(model_state, obs)


class FilterState(NamedTuple):
    """Carried by the scan. HJM: particles (K, N, D); naive: (N^K, K, D).

    `spread` (K,) multiplies each joint's proposal noise: it grows once the joint has been
    lost for `Recovery.after` frames in a row (`lost_run`) and anneals back to 1 once found.
    """

    particles: Float[Array, ...]
    log_weights: Float[Array, ...]
    estimates: Float[Array, "joints dim"]
    model_state: Any
    spread: Float[Array, " joints"]
    lost_run: Int[Array, " joints"]


def initial_state(particles, log_weights, estimates, model_state) -> FilterState:
    """A FilterState with the normal proposal spread and nothing lost."""
    k = estimates.shape[0]
    return FilterState(
        particles,
        log_weights,
        estimates,
        model_state,
        spread=jnp.ones(k, estimates.dtype),
        lost_run=jnp.zeros(k, jnp.int32),
    )


def update_spread(spread, lost_run, lost, recovery: Recovery):
    """This frame's lost flags -> the next (spread, lost_run)."""
    lost_run = jnp.where(lost, lost_run + 1, 0)
    grown = jnp.minimum(spread * recovery.growth, recovery.max_spread)
    shrunk = jnp.maximum(spread * recovery.decay, 1.0)
    new = jnp.where(lost_run >= recovery.after, grown, jnp.where(lost, spread, shrunk))
    return new.astype(spread.dtype), lost_run.astype(jnp.int32)


class StepInfo(NamedTuple):
    """Per-frame diagnostics, stacked by the scan, never carried.

    Per tracked joint (the naive filter's one particle set reports the same numbers for all
    but `refined`): effective sample size, log evidence log p(z_t | z_<t) of the joint's
    factor, the best particle's log-likelihood and similarity, whether the joint is flagged
    lost, and how far the model's `refine` kernel moved its estimate (mm).
    """

    ess: Float[Array, " joints"]
    log_evidence: Float[Array, " joints"]
    max_log_likelihood: Float[Array, " joints"]
    similarity: Float[Array, " joints"]
    lost: Bool[Array, " joints"]
    refined: Float[Array, " joints"]
    cloud: Cloud | None = None  # the filter's particles, when the backward pass needs them
    torso: Float[Array, "points 3"] | None = None  # a tracked torso's points (programs)


class Filter(NamedTuple):
    """`init(key, estimates) -> state`; `step(key, state, obs) -> (state, info)`."""

    init: Callable[[PRNGKeyArray, Array], FilterState]
    step: Callable[[PRNGKeyArray, FilterState, Any], tuple[FilterState, StepInfo]]


def best_of(scored: Scored) -> tuple[Array, tuple[Array, Array]]:
    """(safe log-likelihoods, the best particle's (log-likelihood, similarity))."""
    ll = safe_log_likelihood(scored.log_likelihood)
    best = jnp.argmax(ll)
    return ll, (ll[best], scored.similarity[best])


def lost_at(
    scored: Scored, log_weights: Float[Array, " particles"], lost_similarity
) -> Bool[Array, ""]:
    """Whether a joint is lost: the similarity of the particle its weights prefer (the
    likelihood with a proposal's correction: a particle drawn where the motion model does
    not reach counts for little) is below `lost_similarity`."""
    return scored.similarity[jnp.argmax(log_weights)] < lost_similarity


def safe_log_likelihood(ll: Float[Array, " particles"]) -> Float[Array, " particles"]:
    """Finite log-likelihoods: NaN and -inf become the lowest bound."""
    ll = jnp.nan_to_num(ll, nan=-LOG_LIKELIHOOD_BOUND, neginf=-LOG_LIKELIHOOD_BOUND)
    return jnp.clip(ll, -LOG_LIKELIHOOD_BOUND, LOG_LIKELIHOOD_BOUND)


def effective_sample_size(log_weights: Float[Array, " particles"]) -> Float[Array, ""]:
    """1 / sum(w^2) of normalised log-weights."""
    return jnp.exp(-jax.nn.logsumexp(2.0 * log_weights))


def resample_particles(
    key: PRNGKeyArray,
    particles: Float[Array, "particles ..."],
    log_weights: Float[Array, " particles"],
    *,
    resampler: str,
    threshold: float,
) -> tuple[Float[Array, "particles ..."], Float[Array, " particles"]]:
    """Resample when ESS < threshold * N; return particles and their log-weights before the
    new likelihood (uniform after resampling, carried over otherwise)."""
    n = log_weights.shape[0]
    idx = RESAMPLERS[resampler](key, jnp.exp(log_weights), n)
    do = effective_sample_size(log_weights) < threshold * n
    idx = jnp.where(do, idx, jnp.arange(n, dtype=idx.dtype))
    base = jnp.where(do, jnp.full_like(log_weights, -jnp.log(float(n))), log_weights)
    return particles[idx], base


def reweight(
    base_log_weights: Float[Array, " particles"], log_likelihood: Float[Array, " particles"]
) -> tuple[Float[Array, " particles"], Float[Array, ""], Float[Array, ""]]:
    """Eq. (6) in log space: (normalised log-weights, log evidence, ESS)."""
    ll = safe_log_likelihood(log_likelihood)
    # Shift by the best particle first: near the bound, float32 spacing is coarse enough that
    # adding the base weights directly would round equal likelihoods into unequal weights.
    top = jnp.max(ll)
    unnormalised = base_log_weights + (ll - top)
    log_norm = jax.nn.logsumexp(unnormalised)
    log_weights = unnormalised - log_norm
    return log_weights, log_norm + top, effective_sample_size(log_weights)


def trusted_weights(
    lost: Bool[Array, ""],
    base_log_weights: Float[Array, " particles"],
    log_weights: Float[Array, " particles"],
) -> Float[Array, " particles"]:
    """A lost joint keeps its prediction: its evidence is not trusted, so the weights stay
    those before the likelihood (normalised) and the cloud stays centred on the proposal,
    widening (`spread`) until the joint is found."""
    return jnp.where(lost, base_log_weights - jax.nn.logsumexp(base_log_weights), log_weights)


def weighted_mean(
    log_weights: Float[Array, " particles"], particles: Float[Array, "particles ..."]
) -> Float[Array, ...]:
    """Eq. (7)/(10): sum_k w_k x_k."""
    return jnp.tensordot(jnp.exp(log_weights), particles, axes=1)


def tempering_exponent(
    log_likelihood: Float[Array, " particles"], target_ess: float, iterations: int = 12
) -> Float[Array, ""]:
    """The largest beta in (0, 1] whose weights exp(beta * ll) keep an effective sample size
    of at least `target_ess` (a fraction of N), by bisection: the adaptive schedule of
    tempered SMC, each annealed layer as sharp as the particles allow."""
    ll = safe_log_likelihood(log_likelihood)
    n = ll.shape[0]

    def ess(beta):
        logw = beta * (ll - jnp.max(ll))
        return effective_sample_size(logw - jax.nn.logsumexp(logw)) / n

    def halve(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        ok = ess(mid) >= target_ess
        return jnp.where(ok, mid, lo), jnp.where(ok, hi, mid)

    lo, _ = lax.fori_loop(0, iterations, halve, (jnp.zeros((), ll.dtype), jnp.ones((), ll.dtype)))
    return jnp.where(ess(jnp.ones((), ll.dtype)) >= target_ess, 1.0, jnp.maximum(lo, 1e-4))


def weighted_mode(
    log_weights: Float[Array, " particles"],
    particles: Float[Array, "particles dim"],
    bandwidth: float,
    steps: int,
) -> Float[Array, " dim"]:
    """The dominant mode of a weighted cloud: `steps` of weighted mean shift with a Gaussian
    kernel of std `bandwidth`, from the heaviest particle. Where the cloud has two branches
    (a limb and its mirror image in depth) this stays on the heavier one; eq. (10)'s mean
    would land between them."""

    def shift(_, x):
        d2 = jnp.sum((particles - x) ** 2, axis=-1)
        logk = log_weights - 0.5 * d2 / (bandwidth * bandwidth)
        return weighted_mean(logk - jax.nn.logsumexp(logk), particles)

    return lax.fori_loop(0, steps, shift, particles[jnp.argmax(log_weights)])


def scan_frames(
    step: Callable,
    key: PRNGKeyArray,
    state: FilterState,
    observations: Any,
    frame_indices: Int[Array, " frames"],
    valid: Bool[Array, " frames"],
) -> tuple[FilterState, tuple[Array, StepInfo]]:
    """Run `step` over frames in one `lax.scan`; the key of frame t is `fold_in(key, t)`.

    Frames with `valid` False (padding of the last chunk) leave the state untouched, so how a
    video is cut into chunks never changes the result.
    """

    def _step(state, inputs):
        """Filter one frame, or pass a padded one through."""
        obs, t, ok = inputs
        new_state, info = step(jax.random.fold_in(key, t), state, obs)
        # A select, not a lax.cond: skipping the work of padded frames (at most one chunk's
        # worth per sequence) cost more than it saved, measured (about 20% per frame).
        new_state = jax.tree.map(lambda a, b: jnp.where(ok, a, b), new_state, state)
        return new_state, (new_state.estimates, info)

    return lax.scan(_step, state, (observations, frame_indices, valid))


def shape_of(x) -> jax.ShapeDtypeStruct:
    """An array's shape and dtype alone, as a program sees an uncommitted argument: a traced
    program's `out_info` carries a sharding, and a shape with one lowers to another module
    (so a program compiled ahead from it would be compiled again at its call)."""
    return jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=getattr(x, "weak_type", False))
