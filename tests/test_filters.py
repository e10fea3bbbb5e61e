"""Both filters on a linear-Gaussian toy against a Kalman filter, through the same interface
as the arm; the naive filter's blocked likelihood against a loop; padded frames."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjm_jax.filters.base import (
    ChainModel,
    Scored,
    best_of,
    lost_at,
    resample_particles,
    reweight,
    scan_frames,
    trusted_weights,
    update_spread,
    weighted_mean,
)
from hjm_jax.filters.hjm import make_hjm_filter
from hjm_jax.filters.naive import make_naive_filter
from hjm_jax.settings import Recovery

A, Q, R = 0.9, 4.0, 9.0  # x_t = A x_{t-1} + N(0, Q); y_t = x_t + N(0, R), per coordinate
T, K = 15, 2


class ToyModel:
    """Two joints of a chain with independent linear-Gaussian dynamics and observations:
    the hierarchical factorisation is then exact, so both filters must match a Kalman filter.
    Written against the `ChainModel` protocol only, like the arm model."""

    parents = (-1, 0)

    def __init__(self, lost_similarity=-np.inf):
        self.lost_similarity = jnp.float32(lost_similarity)

    def init_state(self, estimates):
        return jnp.zeros((), estimates.dtype)

    def update_state(self, model_state, estimates, lost, obs):
        return model_state

    def predict(self, ctx, x):
        return A * x

    def perturb(self, key, ctx, x, spread):
        return x + jnp.sqrt(Q) * jax.random.normal(key, x.shape, x.dtype)

    def propose(self, key, ctx, means, spread):
        return self.perturb(key, ctx, means, spread), jnp.zeros(means.shape[0])

    def log_likelihood(self, j, x, obs):
        return -0.5 * jnp.sum((obs[j] - x) ** 2, -1) / R

    def score(self, ctx, x):
        ll = self.log_likelihood(ctx.j, x, ctx.obs)
        return Scored(ll, ll)

    def score_chain(self, x, model_state, obs):
        ll = -0.5 * jnp.sum((obs[None] - x) ** 2, (-1, -2)) / R
        return Scored(ll, ll)

    def estimate(self, ctx, log_weights, x):
        return weighted_mean(log_weights, x)

    def refine(self, ctx, estimate):
        return estimate, jnp.zeros((), estimate.dtype)


def toy_model(lost_similarity=-np.inf) -> ChainModel:
    return ToyModel(lost_similarity)


def kalman(x0, ys):
    m, P = x0.astype(np.float64), 0.0
    means, variances = [], []
    for y in ys:
        m_pred, P_pred = A * m, A * A * P + Q
        gain = P_pred / (P_pred + R)
        m, P = m_pred + gain * (y - m_pred), (1 - gain) * P_pred
        means.append(m)
        variances.append(P)
    return np.array(means), np.array(variances)


def simulate(seed):
    rng = np.random.default_rng(seed)
    x = np.zeros((K, 3))
    x0 = x.copy()
    ys = []
    for _ in range(T):
        x = A * x + rng.normal(0, np.sqrt(Q), x.shape)
        ys.append(x + rng.normal(0, np.sqrt(R), x.shape))
    return x0, np.array(ys)


def run_with_moments(filt, x0, ys, particles_axis, num_runs):
    """Posterior means and variances per frame from `num_runs` independent runs (vmapped keys)."""
    state = filt.init(jax.random.PRNGKey(0), jnp.asarray(x0, jnp.float32))

    def one_run(key):
        def body(state, inputs):
            y, t = inputs
            state, _ = filt.step(jax.random.fold_in(key, t), state, y)
            if particles_axis == "hjm":  # (K, N, D), (K, N)
                mean = jax.vmap(weighted_mean)(state.log_weights, state.particles)
                var = jax.vmap(weighted_mean)(state.log_weights, state.particles**2) - mean**2
            else:  # (N, K, D), (N,)
                mean = weighted_mean(state.log_weights, state.particles)
                var = weighted_mean(state.log_weights, state.particles**2) - mean**2
            return state, (state.estimates, mean, var)

        return jax.lax.scan(body, state, (jnp.asarray(ys, jnp.float32), jnp.arange(1, T + 1)))[1]

    keys = jax.random.split(jax.random.PRNGKey(42), num_runs)
    return [np.asarray(o, np.float64) for o in jax.jit(jax.vmap(one_run))(keys)]


@pytest.mark.parametrize("method", ["hjm", "naive"])
def test_filter_matches_kalman(method):
    """Averaged over independent runs, posterior mean and variance match the Kalman filter
    within Monte-Carlo error estimated from the runs' own spread."""
    n, runs = 4000, 16
    model = toy_model()
    make = make_hjm_filter if method == "hjm" else make_naive_filter
    filt = make(model, num_particles=n)
    z_mean, z_var = [], []
    for seed in range(3):
        x0, ys = simulate(seed)
        km, kv = kalman(x0, ys)
        est, mean, var = run_with_moments(filt, x0, ys, method, runs)
        np.testing.assert_allclose(est, mean, atol=1e-3)  # the estimate is the weighted mean
        for value, want in ((mean, km), (var, kv[:, None, None])):
            se = value.std(0, ddof=1) / np.sqrt(runs)
            z = (value.mean(0) - want) / se
            (z_mean if value is mean else z_var).append(z)
    z_mean, z_var = np.concatenate(z_mean), np.concatenate(z_var)
    # t statistics with 15 degrees of freedom over 270 values each: a max of ~4 is typical.
    for z in (z_mean, z_var):
        assert np.abs(z).max() < 6.0, np.abs(z).max()
        assert np.mean(z**2) < 1.6, np.mean(z**2)


@pytest.mark.parametrize("threshold", [-np.inf, -0.3, np.inf])
def test_lost_flags_follow_the_best_similarity_and_diagnostics_are_sane(threshold):
    """A joint is flagged lost exactly when its best particle's similarity (here its
    log-likelihood) is below the threshold: never at -inf, always at +inf, and, at -0.3,
    in the frames where it is (some of the 30 flags are raised, some not: checked)."""
    model = toy_model(threshold)
    filt = make_hjm_filter(model, num_particles=500)
    x0, ys = simulate(5)
    state = filt.init(jax.random.PRNGKey(0), jnp.asarray(x0, jnp.float32))
    valid = jnp.ones(T, bool)
    state, (est, info) = jax.jit(
        lambda s: scan_frames(
            filt.step,
            jax.random.PRNGKey(1),
            s,
            jnp.asarray(ys, jnp.float32),
            jnp.arange(1, T + 1),
            valid,
        )
    )(state)
    ess = np.asarray(info.ess)
    assert ess.shape == (T, K) and np.all((ess >= 1) & (ess <= 500 + 1e-3))
    assert np.all(np.isfinite(np.asarray(info.log_evidence)))
    lost, best = np.asarray(info.lost), np.asarray(info.similarity)
    np.testing.assert_array_equal(lost, best < threshold)
    if np.isfinite(threshold):
        assert 0 < lost.sum() < lost.size, lost.sum()
    else:
        assert lost.all() == (threshold > 0) and lost.any() == (threshold > 0)


def test_a_joint_is_lost_by_the_particle_its_weights_prefer():
    """`lost_at` reads the similarity of the particle the weights prefer, not the one of
    the highest likelihood: a particle the motion model does not reach (a proposal's
    correction far below 0) cannot keep a joint found, nor flag it lost."""
    scored = Scored(jnp.asarray([0.0, 5.0, 1.0]), jnp.asarray([0.9, 0.1, 0.8]))
    _, (top_ll, top_sim) = best_of(scored)
    assert float(top_ll) == 5.0 and float(top_sim) == pytest.approx(0.1)
    unreached = jnp.asarray([0.0, -50.0, 0.0])
    assert not bool(lost_at(scored, scored.log_likelihood + unreached, 0.3))
    assert bool(lost_at(scored, scored.log_likelihood, 0.3))
    lost_found = Scored(scored.log_likelihood, jnp.asarray([0.1, 0.9, 0.2]))
    assert bool(lost_at(lost_found, lost_found.log_likelihood + unreached, 0.3))


def test_padded_frames_leave_state_untouched():
    model = toy_model()
    filt = make_hjm_filter(model, num_particles=64)
    x0, ys = simulate(1)
    state0 = filt.init(jax.random.PRNGKey(0), jnp.asarray(x0, jnp.float32))
    run = jax.jit(
        lambda s, ys, ts, ok: scan_frames(filt.step, jax.random.PRNGKey(3), s, ys, ts, ok)
    )
    ys = jnp.asarray(ys, jnp.float32)
    ts = jnp.arange(1, T + 1)
    full, (est_full, _) = run(state0, ys, ts, jnp.ones(T, bool))
    # First 9 frames, then the rest in a chunk padded with garbage frames.
    mid, (est_a, _) = run(state0, ys.at[9:].set(1e6), ts, jnp.arange(T) < 9)
    pad = jnp.concatenate([ys[9:], jnp.full((9, K, 3), -1e6, jnp.float32)])
    end, (est_b, _) = run(
        mid, pad, jnp.concatenate([ts[9:], jnp.zeros(9, ts.dtype)]), jnp.arange(T) < 6
    )
    np.testing.assert_array_equal(np.asarray(est_full[:9]), np.asarray(est_a[:9]))
    np.testing.assert_array_equal(np.asarray(est_full[9:]), np.asarray(est_b[:6]))
    for a, b in zip(jax.tree.leaves(full), jax.tree.leaves(end), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_nan_likelihoods_never_reach_the_estimates():
    model = toy_model()
    model.log_likelihood = lambda j, x, obs: jnp.full(x.shape[0], jnp.nan)
    filt = make_hjm_filter(model, num_particles=32)
    state = filt.init(jax.random.PRNGKey(0), jnp.zeros((K, 3), jnp.float32))
    state, info = jax.jit(filt.step)(jax.random.PRNGKey(1), state, jnp.zeros((K, 3), jnp.float32))
    assert np.all(np.isfinite(np.asarray(state.estimates)))
    np.testing.assert_allclose(np.asarray(info.ess), 32.0, rtol=1e-4)  # equal weights


class ChainToy(ToyModel):
    """A chain whose child depends on its parent: the parent follows the toy's dynamics and
    the child keeps an offset from it that does, `x_c = x_p + d`, `d_t = A d_{t-1} + N(0, Q)`;
    each joint is observed with noise R. The naive filter samples this joint model, so it must
    match the joint-state Kalman filter; the HJM filter samples the child given the parent's
    estimate, so it must match the cascade: a Kalman filter on the parent, then one on the
    offset observed as `y_c - parent estimate`."""

    def predict(self, ctx, x):
        if ctx.parent_now is None:
            return A * x
        return ctx.parent_now + A * (x - ctx.parent_prev)


def simulate_chain(seed):
    rng = np.random.default_rng(seed)
    xp, d = np.zeros(3), np.zeros(3)
    ys = []
    for _ in range(T):
        xp = A * xp + rng.normal(0, np.sqrt(Q), 3)
        d = A * d + rng.normal(0, np.sqrt(Q), 3)
        x = np.stack([xp, xp + d])
        ys.append(x + rng.normal(0, np.sqrt(R), x.shape))
    return np.zeros((K, 3)), np.array(ys)


def joint_kalman(ys):
    """Exact posterior means (T, K, 3) and variances (T, K) of both joints, per coordinate:
    state (x_p, d), transition A I, observation [[1, 0], [1, 1]]."""
    F, H = A * np.eye(2), np.array([[1.0, 0.0], [1.0, 1.0]])
    means, variances = [], []
    m, P = np.zeros((3, 2)), np.zeros((2, 2))
    for y in ys:
        m, P = m @ F.T, F @ P @ F.T + Q * np.eye(2)
        S = H @ P @ H.T + R * np.eye(2)
        gain = P @ H.T @ np.linalg.inv(S)
        m = m + (y.T - m @ H.T) @ gain.T
        P = (np.eye(2) - gain @ H) @ P
        means.append((m @ H.T).T)
        variances.append(np.diag(H @ P @ H.T))
    return np.array(means), np.array(variances)


def cascade_kalman(ys):
    """The HJM filter's answer: the parent's Kalman filter, then the offset's, observed as
    the child's observation less the parent's estimate."""
    mp, vp = kalman(np.zeros(3), ys[:, 0])
    md, vd = kalman(np.zeros(3), ys[:, 1] - mp)
    return np.stack([mp, mp + md], 1), np.stack([vp, vd], 1)


@pytest.mark.parametrize("method", ["hjm", "naive"])
def test_a_child_that_depends_on_its_parent(method):
    """The hierarchy against exact answers on a dependent chain (z statistics over runs, as
    above); and the two answers do differ here, so matching one is not matching both. The
    naive filter's six-dimensional particles carry a finite-N bias in the variance (about
    0.5 % low at 4000, z up to 6.8): it runs with 16000."""
    n, runs = (4000 if method == "hjm" else 16000), 16
    make = make_hjm_filter if method == "hjm" else make_naive_filter
    filt = make(ChainToy(), num_particles=n)
    z_mean, z_var, gaps = [], [], []
    for seed in range(3):
        x0, ys = simulate_chain(seed)
        exact = joint_kalman(ys) if method == "naive" else cascade_kalman(ys)
        other = cascade_kalman(ys) if method == "naive" else joint_kalman(ys)
        _, mean, var = run_with_moments(filt, x0, ys, method, runs)
        for value, want, z in ((mean, exact[0], z_mean), (var, exact[1][..., None], z_var)):
            se = value.std(0, ddof=1) / np.sqrt(runs)
            z.append(((value.mean(0) - want) / se).ravel())
        se = mean.std(0, ddof=1) / np.sqrt(runs)
        gaps.append(((other[0] - exact[0]) / se)[:, 1].ravel())  # the child's mean
    for z in (np.concatenate(z_mean), np.concatenate(z_var)):
        assert np.abs(z).max() < 6.0, np.abs(z).max()
        assert np.mean(z**2) < 1.6, np.mean(z**2)
    assert np.abs(np.concatenate(gaps)).max() > 10.0  # the other answer is far outside


def test_recovery_schedule_against_a_loop():
    """`update_spread` against the schedule as `Recovery` states it, frame by frame: after
    `after` lost frames in a row the spread grows by `growth` a frame up to `max_spread`;
    while lost before that it holds; once found it shrinks by `decay` a frame back to 1."""
    rec = Recovery(after=3, growth=1.5, max_spread=4.0, decay=0.7)
    rng = np.random.default_rng(0)
    lost_seq = rng.random((60, 2)) < 0.45
    lost_seq[10:20, 0] = True  # a long loss: the spread reaches its cap
    spread, run = jnp.ones(2, jnp.float32), jnp.zeros(2, jnp.int32)
    want_spread, want_run = np.ones(2), np.zeros(2, int)
    reached = 0.0
    for lost in lost_seq:
        spread, run = jax.jit(update_spread, static_argnums=3)(spread, run, jnp.asarray(lost), rec)
        for j in range(2):
            want_run[j] = want_run[j] + 1 if lost[j] else 0
            if want_run[j] >= rec.after:
                want_spread[j] = min(want_spread[j] * rec.growth, rec.max_spread)
            elif not lost[j]:
                want_spread[j] = max(want_spread[j] * rec.decay, 1.0)
        np.testing.assert_array_equal(np.asarray(run), want_run)
        np.testing.assert_allclose(np.asarray(spread), want_spread, rtol=1e-6)
        reached = max(reached, float(np.asarray(spread).max()))
    assert reached == pytest.approx(rec.max_spread)  # the cap was reached and held


def test_reweight_evidence_and_bad_likelihoods():
    """Log evidence log sum_i exp(base_i + ll_i) against float64; a NaN or -inf particle gets
    no weight (it is put at the lowest bound, not the highest); a lost joint's weights are
    its base weights normalised."""
    base = jnp.log(jnp.asarray([0.1, 0.2, 0.3, 0.4], jnp.float32))
    ll = jnp.asarray([-3.0, -1.0, -2.0, -5.0], jnp.float32)
    logw, log_ev, ess = reweight(base, ll)
    want = np.log(np.sum(np.exp(np.asarray(base, np.float64) + np.asarray(ll, np.float64))))
    assert float(log_ev) == pytest.approx(want, abs=1e-5)
    w = np.exp(np.asarray(logw, np.float64))
    assert w.sum() == pytest.approx(1.0, abs=1e-6)
    assert float(ess) == pytest.approx(1.0 / np.sum(w**2), rel=1e-5)
    bad = jnp.asarray([0.0, jnp.nan, -jnp.inf, -1.0], jnp.float32)
    w = np.exp(np.asarray(reweight(base, bad)[0], np.float64))
    assert w[1] < 1e-30 and w[2] < 1e-30 and w[0] > 0.4
    unnormalised = base + 3.0
    kept = trusted_weights(jnp.bool_(True), unnormalised, logw)
    np.testing.assert_allclose(np.asarray(kept), np.asarray(base), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(trusted_weights(jnp.bool_(False), base, logw)), logw)
    # resampled particles come back with normalised uniform weights, others with their own
    x = jnp.arange(4.0)[:, None]
    for threshold, want in ((float("inf"), np.full(4, np.log(0.25))), (0.0, np.asarray(logw))):
        _, carried = resample_particles(
            jax.random.PRNGKey(0), x, logw, resampler="systematic", threshold=threshold
        )
        np.testing.assert_allclose(np.asarray(carried), want, atol=1e-6)


class TreeToy(ChainToy):
    """A tree of the torso's shape on the chain toy's dynamics: a root with two children
    (the shoulders), each with a child of its own (the elbows), every joint an offset from
    its parent that follows `d_t = A d_{t-1} + N(0, Q)`, every joint observed with noise R."""

    parents = (-1, 0, 0, 1, 2)


def simulate_tree(seed, parents=TreeToy.parents):
    rng = np.random.default_rng(seed)
    offsets = np.zeros((len(parents), 3))
    ys = []
    for _ in range(T):
        offsets = A * offsets + rng.normal(0, np.sqrt(Q), offsets.shape)
        x = ancestry(parents) @ offsets
        ys.append(x + rng.normal(0, np.sqrt(R), x.shape))
    return np.zeros((len(parents), 3)), np.array(ys)


def ancestry(parents):
    """(K, K) 0/1: row j sums joint j's offset and its ancestors' (positions from offsets)."""
    out = np.eye(len(parents))
    for j, p in enumerate(parents):
        if p >= 0:
            out[j] += out[p]
    return out


def tree_kalman(ys, parents):
    """The joint model's exact posterior means and variances of every joint's position:
    state the offsets, observation the positions (`ancestry`)."""
    k = len(parents)
    F, H = A * np.eye(k), ancestry(parents)
    means, variances = [], []
    m, P = np.zeros((3, k)), np.zeros((k, k))
    for y in ys:
        m, P = m @ F.T, F @ P @ F.T + Q * np.eye(k)
        gain = P @ H.T @ np.linalg.inv(H @ P @ H.T + R * np.eye(k))
        m = m + (y.T - m @ H.T) @ gain.T
        P = (np.eye(k) - gain @ H) @ P
        means.append((m @ H.T).T)
        variances.append(np.diag(H @ P @ H.T))
    return np.array(means), np.array(variances)


def tree_cascade(ys, parents):
    """The HJM filter's answer on a tree: top-down, each joint's offset filtered on its own,
    observed as its observation less its parent's estimate."""
    means, variances = [None] * len(parents), [None] * len(parents)
    for j, p in enumerate(parents):
        above = means[p] if p >= 0 else 0.0
        m, v = kalman(np.zeros(3), ys[:, j] - above)
        means[j], variances[j] = above + m, v
    return np.stack(means, 1), np.stack(variances, 1)


def test_a_tree_against_a_cascade_of_kalman_filters():
    """The HJM filter over a tree (a root with two children and two grandchildren, the
    torso's shape) against the cascade of Kalman filters it factorises into, every joint's
    posterior mean and variance at every frame (z statistics over runs, bounds as for the
    chain); the joint model's exact answer differs from the cascade's (checked), so the test
    tells a tree filtered top-down from one filtered whole."""
    parents, n, runs = TreeToy.parents, 4000, 16
    filt = make_hjm_filter(TreeToy(), num_particles=n)
    z_mean, z_var, gaps = [], [], []
    for seed in range(2):
        x0, ys = simulate_tree(seed)
        exact, other = tree_cascade(ys, parents), tree_kalman(ys, parents)
        _, mean, var = run_with_moments(filt, x0, ys, "hjm", runs)
        for value, want, z in ((mean, exact[0], z_mean), (var, exact[1][..., None], z_var)):
            se = value.std(0, ddof=1) / np.sqrt(runs)
            z.append(((value.mean(0) - want) / se).ravel())
        se = mean.std(0, ddof=1) / np.sqrt(runs)
        gaps.append(((other[0] - exact[0]) / se)[:, 1:].ravel())  # the joints below the root
    for z in (np.concatenate(z_mean), np.concatenate(z_var)):
        assert np.abs(z).max() < 6.0, np.abs(z).max()
        assert np.mean(z**2) < 1.6, np.mean(z**2)
    assert np.abs(np.concatenate(gaps)).max() > 10.0
