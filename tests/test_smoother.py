"""The backward pass: against the Rauch-Tung-Striebel smoother on a linear-Gaussian chain
(through the HJM filter and the same interface as the arm), the vectorised recursion
against loops over particles, chunking, and the arm's bone lengths."""

import json
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import program_events
from test_filters import A, ChainToy, Q, T, kalman, simulate_chain

import hjm_jax as hjm
from hjm_jax.data.calibration import project_points
from hjm_jax.data.keypoints import write_keypoints_csv
from hjm_jax.filters.base import Prior, scan_frames, weighted_mean
from hjm_jax.filters.hjm import make_hjm_filter
from hjm_jax.filters.smoother import (
    Later,
    backward_weights,
    compile_ahead,
    compose,
    smooth_track,
    transition_log_density,
)
from hjm_jax.tracking import programs


class SmoothedToy(ChainToy):
    """The dependent chain of test_filters with its prior stated for the backward pass."""

    def prior(self, ctx, spread):
        return Prior(
            jnp.float32(A),
            jnp.zeros(3, jnp.float32),
            (jnp.sqrt(Q) * jnp.eye(3, dtype=jnp.float32))[None],
            jnp.zeros(1, jnp.float32),
        )

    def anchors(self):
        return jnp.zeros((2, 3), jnp.float32), jnp.zeros(2, jnp.float32)


def second_moment(log_weights, x):
    return weighted_mean(log_weights, x * x)


def rts(ys):
    """Kalman filter, then the Rauch-Tung-Striebel smoother, per coordinate (x_0 = 0 known)."""
    means, variances = kalman(np.zeros(ys.shape[1:]), ys)
    sm, sv = means.copy(), variances.copy()
    for t in range(len(ys) - 2, -1, -1):
        predicted = A * A * variances[t] + Q
        gain = variances[t] * A / predicted
        sm[t] = means[t] + gain * (sm[t + 1] - A * means[t])
        sv[t] = variances[t] + gain * gain * (sv[t + 1] - predicted)
    return sm, sv


def cascade_rts(ys):
    """The backward pass's answer on the chain: the parent smoothed (RTS), and the child's
    offset from the parent's forward estimate, observed as y_c less it, smoothed too."""
    mp, _ = kalman(np.zeros(3), ys[:, 0])
    sp, vp = rts(ys[:, 0])
    sd, vd = rts(ys[:, 1] - mp)
    return (sp, sd), (vp, vd)


def forward_runs(model, n, ys, keys):
    """The HJM filter over `ys` once per key (vmapped): estimates (runs, T, K, 3) and the
    clouds, frames after the runs' axis."""
    filt = make_hjm_filter(model, num_particles=n, keep_clouds=True)
    state = filt.init(keys[0], jnp.zeros((2, 3), jnp.float32))
    ts = jnp.arange(1, T + 1)

    def one(key):
        _, (est, info) = scan_frames(
            filt.step, key, state, jnp.asarray(ys, jnp.float32), ts, jnp.ones(T, bool)
        )
        return est, info.cloud

    est, clouds = jax.jit(jax.vmap(one))(keys)
    return np.asarray(est), jax.tree.map(np.asarray, clouds)


def forward(model, n, ys, key):
    est, clouds = forward_runs(model, n, ys, key[None])
    return est[0], jax.tree.map(lambda a: a[0], clouds)


def test_backward_pass_matches_rts():
    """Over independent runs, smoothed means and variances (the parent's, and the child's
    offset from its parent's forward estimate) match the cascade of RTS smoothers within
    Monte-Carlo error from the runs' own spread, at every frame; the forward pass's do not
    (so matching is not already true of the filter)."""
    n, runs = 1000, 16
    model = SmoothedToy()
    z_all, gaps = [], []
    for seed in range(2):
        _, ys = simulate_chain(seed)
        (sp, sd), (vp, vd) = cascade_rts(ys)
        got = {k: [] for k in ("mp", "md", "vp", "vd", "fp")}
        keys = jax.random.split(jax.random.PRNGKey(seed), runs)
        ests, all_clouds = forward_runs(model, n, ys, keys)
        for r in range(runs):
            est, clouds = ests[r], jax.tree.map(lambda a, r=r: a[r], all_clouds)
            kw = dict(parents=model.parents, centres=np.zeros((2, 3)), radii=np.zeros(2))
            mean, _ = smooth_track(clouds, est, point=weighted_mean, **kw)
            second, _ = smooth_track(clouds, est, point=second_moment, **kw)
            got["mp"].append(mean[:, 0])
            # The child (radius 0) sits where the forward pass's coordinates put it: its
            # parent's forward estimate plus its smoothed offset.
            offset = mean[:, 1] - est[:, 0]
            got["md"].append(offset)
            got["vp"].append(second[:, 0] - mean[:, 0] ** 2)
            got["vd"].append(second[:, 1] - est[:, 0] - offset**2)
            got["fp"].append(est[:, 0])
        got = {k: np.array(v, np.float64) for k, v in got.items()}
        for key, want in (("mp", sp), ("md", sd), ("vp", vp[:, None]), ("vd", vd[:, None])):
            se = got[key].std(0, ddof=1) / np.sqrt(runs)
            z_all.append(((got[key].mean(0) - want) / se).ravel())
        se = got["fp"].std(0, ddof=1) / np.sqrt(runs)
        gaps.append(((got["fp"].mean(0) - sp) / se)[:-1].ravel())  # the last frame agrees
    z = np.concatenate(z_all)
    # t statistics with 15 degrees of freedom over 360 values, strongly correlated from frame
    # to frame (a smoothed frame leans on its neighbours): measured max 4.6 and mean square
    # 1.49 (a finite-N particle smoother's variances run slightly low: mean z -0.5 there);
    # bounds 6 and 2.
    assert np.abs(z).max() < 6.0, np.abs(z).max()
    assert np.mean(z**2) < 2.0, np.mean(z**2)
    assert np.abs(np.concatenate(gaps)).max() > 10.0  # forward means are far outside


def test_backward_weights_against_loops():
    """The vectorised recursion and mixture density against loops over particle pairs."""
    rng = np.random.default_rng(0)
    m, n, dim = 7, 5, 3
    trils = np.stack([np.tril(rng.normal(size=(dim, dim))) + 3 * np.eye(dim) for _ in range(2)])
    prior = Prior(
        np.float32(0.8),
        rng.normal(size=dim).astype(np.float32),
        trils.astype(np.float32),
        np.log([0.7, 0.3]).astype(np.float32),
    )
    earlier = rng.normal(size=(m, dim)).astype(np.float32)
    later = rng.normal(size=(n, dim)).astype(np.float32)
    logw = np.log(rng.dirichlet(np.ones(m))).astype(np.float32)
    later_logw = np.log(rng.dirichlet(np.ones(n))).astype(np.float32)

    def density(x, y):  # f(x | y)
        total = 0.0
        for c in range(2):
            cov = trils[c] @ trils[c].T
            r = x - (0.8 * y + prior.mean)
            q = r @ np.linalg.solve(cov, r)
            total += np.exp(prior.log_fractions[c] - 0.5 * q) / np.sqrt(
                (2 * np.pi) ** dim * np.linalg.det(cov)
            )
        return total

    f = np.array([[density(later[k], earlier[i]) for i in range(m)] for k in range(n)])
    np.testing.assert_allclose(np.exp(transition_log_density(prior, later, earlier)), f, rtol=1e-4)
    w, wl = np.exp(logw), np.exp(later_logw)
    want = np.array(
        [
            w[i] * sum(wl[k] * f[k, i] / sum(w[q] * f[k, q] for q in range(m)) for k in range(n))
            for i in range(m)
        ]
    )
    got = backward_weights(logw, earlier, Later(later, later_logw, prior))
    np.testing.assert_allclose(np.exp(got), want / want.sum(), rtol=1e-4)


@pytest.mark.parametrize("chunk", [1, 4, 64])
def test_chunks_change_nothing(chunk):
    """The pass over chunks of any length (padding the first) gives the same answer."""
    model = SmoothedToy()
    _, ys = simulate_chain(0)
    est, clouds = forward(model, 64, ys, jax.random.PRNGKey(0))
    kw = dict(parents=model.parents, centres=np.zeros((2, 3)), radii=np.zeros(2))
    want = smooth_track(clouds, est, point=weighted_mean, chunk=T, **kw)
    got = smooth_track(clouds, est, point=weighted_mean, chunk=chunk, **kw)
    for a, b in zip(want, got, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(want[0][-1], est[-1], atol=1e-3)  # the last frame is its own


@pytest.mark.parametrize("last_options", [(), programs.once_options()], ids=["xla", "once"])
def test_the_backward_pass_compiled_ahead_compiles_nothing_more(last_options):
    """`compile_ahead` with one frame's shapes compiles the programs `smooth_track` then
    runs, the last frame's at its own options too: its own calls lower and compile nothing
    (chunks of 5 and 6: shapes no other test uses), and the answer is the one without it."""
    model = SmoothedToy()
    _, ys = simulate_chain(0)
    est, clouds = forward(model, 64, ys, jax.random.PRNGKey(0))
    frame = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape[1:], a.dtype), clouds)
    chunk = 5 if not last_options else 6
    kw = dict(parents=model.parents, point=weighted_mean, chunk=chunk, last_options=last_options)
    with program_events() as ahead:
        compile_ahead(frame, **kw)
    assert ahead["compile"]["jit(backward_chunk)"] == 1, ahead
    # float32 anchors: float64 ones would compile a conversion (not the backward pass's).
    anchors = dict(centres=np.zeros((2, 3), np.float32), radii=np.zeros(2, np.float32))
    with program_events() as events:
        got = smooth_track(clouds, est, **anchors, **kw)
    assert not +events["lower"] and not +events["compile"], events
    want = smooth_track(clouds, est, **anchors, **{**kw, "chunk": T, "last_options": ()})
    for a, b in zip(want, got, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4)


def test_compose_keeps_bones():
    """Children go onto their spheres about their parents' smoothed positions, through where
    the forward pass's coordinates put them."""
    points = jnp.asarray([[1.0, 2.0, 3.0], [3.0, 0.0, 4.0], [0.0, 0.0, -2.0]])
    origins = jnp.asarray([[0.0, 0.0, 0.0], [0.0, 2.0, 3.0], [5.0, 0.0, 8.0]])
    radii = jnp.asarray([0.0, 10.0, 7.0])
    out = np.asarray(compose(points, origins, (-1, 0, 1), jnp.zeros((3, 3)), radii))
    np.testing.assert_allclose(out[0], [1, 2, 3])
    # The elbow: (3, 2, 7) seen from the shoulder (1, 2, 3) is (2, 0, 4), stretched to 10.
    np.testing.assert_allclose(out[1] - out[0], 10 * np.array([2, 0, 4]) / np.sqrt(20), rtol=1e-6)
    want = np.array([5.0, 0.0, 6.0]) - out[1]
    np.testing.assert_allclose(out[2] - out[1], 7 * want / np.linalg.norm(want), rtol=1e-5)


@pytest.fixture(scope="module")
def arm_tracks(scene_sequence):
    """A rendered swing tracked forward and smoothed, tracker seeds 0-2 (N = 100)."""
    frames, cam, truth = scene_sequence
    seq = hjm.Sequence.from_arrays([frames[:40]], [cam], truth[0], truth=truth[:40])
    runs = [
        (hjm.track(seq, particles=100, seed=s), hjm.track(seq, particles=100, seed=s, smooth=True))
        for s in range(3)
    ]
    return seq, runs


def test_smoothed_arm_track(arm_tracks):
    """The smoothed track starts at the given pose, keeps every bone's length, reports its
    effective sample size per frame, and tracks as the forward one does: each seed's mean
    error within 5 mm of the forward track's and below 0.4 of holding the first pose's
    (measured on seeds 0-2: smoothed 0.1 mm below to 2.0 above forward, both 17-20 mm
    against 99 for holding the first pose: the backward pass does not pay here,
    docs/records/2026-12-19-backward-pass.md)."""
    seq, runs = arm_tracks
    truth = seq.truth
    bones = np.linalg.norm(np.diff(truth[0], axis=0), axis=-1)
    err = lambda joints: np.linalg.norm(joints - truth, axis=-1)[1:].mean()  # noqa: E731
    still = err(np.broadcast_to(truth[:1], truth.shape))
    for forward, smoothed in runs:
        j = smoothed.joints
        np.testing.assert_allclose(j[0], truth[0], atol=1e-3)
        lengths = np.linalg.norm(np.diff(j, axis=1), axis=-1)
        np.testing.assert_allclose(lengths, np.broadcast_to(bones, lengths.shape), rtol=1e-4)
        ess = smoothed.info["smoothed_ess"]
        assert ess.shape == (len(j), 3) and np.all((ess >= 1 - 1e-3) & (ess <= 100 + 1e-3))
        assert "smoothed_ess" not in forward.info
        assert abs(err(smoothed.joints) - err(forward.joints)) < 5.0
        assert err(smoothed.joints) < 0.4 * still


def test_smoothed_chunks(arm_tracks):
    """How the video is cut into chunks changes neither pass (within float32 rounding)."""
    seq, runs = arm_tracks
    other = hjm.track(seq, particles=100, seed=0, smooth=True, chunk_size=16)
    np.testing.assert_allclose(other.joints, runs[0][1].joints, atol=1e-2)


def test_smooth_command_line(tmp_path, scene_sequence, capsys):
    """`hjm track --smooth` writes the smoothed track and its effective sample sizes, the
    same as the library's."""
    from test_io import make_folder

    from hjm_jax.app.cli import main
    from hjm_jax.data.files import read_joint_csv

    frames, cam, truth = scene_sequence
    folder = make_folder(tmp_path / "seq", frames[:12], cam, truth[:12])
    out, info = tmp_path / "t.csv", tmp_path / "info.json"
    argv = ["track", str(folder), "--out", str(out), "--particles", "50", "--smooth"]
    assert main([*argv, "--info", str(info)]) == 0
    assert "ms/frame incl. compile, backward pass " in capsys.readouterr().out
    seq = hjm.load_sequence(folder)
    want = hjm.track(seq, particles=50, smooth=True)
    np.testing.assert_allclose(read_joint_csv(out), want.joints, atol=1e-3)
    got = json.loads(info.read_text())["smoothed_ess"]
    np.testing.assert_allclose(got, want.info["smoothed_ess"], rtol=1e-5)


def _stub(keypoints=True, frames=240, arm="right", torso=False):
    """What `RunOptions.smooths` reads of a sequence."""
    return SimpleNamespace(
        has_keypoints=keypoints, num_frames=frames, arm=arm, has_torso=torso, name="stub"
    )


def test_the_backward_pass_runs_by_default_where_the_sequence_has_keypoints():
    """`smooth=None` (the default): the backward pass for a sequence with keypoints (the HJM
    filter, no tracked torso), not for one without, nor for the naive filter; True and False
    are obeyed whatever the sequence. A recording whose particles would take more than its
    share of `smooth_bound` on the host (N (D + 1) float32 and the prior, per joint, arm and
    frame: 3,296 bytes a joint at N = 200; the bound shared by the sequences tracked at
    once) is tracked forward only, with a warning."""
    from hjm_jax.errors import HJMWarning
    from hjm_jax.tracking.options import SMOOTH_BY_DEFAULT_BYTES, resolve, smooth_bound
    from hjm_jax.tracking.stream import backward_pass

    default = resolve()
    assert default.smooth is None
    assert default.smooths(_stub()) and not default.smooths(_stub(keypoints=False))
    assert not resolve(method="naive", root="fixed", particles=10).smooths(_stub())
    assert resolve(smooth=True).smooths(_stub(keypoints=False))
    assert not resolve(smooth=False).smooths(_stub())
    auto = hjm.Settings().torso._replace(use="auto")
    torso = resolve(settings=hjm.Settings().replace(torso=auto))
    assert not torso.smooths(_stub(torso=True)) and torso.smooths(_stub())
    assert default.smooth_bytes(_stub(frames=10)) == 3 * (200 * 4 + 24) * 4 * 10
    both = _stub(arm="both", frames=10)
    assert default.smooth_bytes(both) == 2 * default.smooth_bytes(_stub(frames=10))
    assert smooth_bound() <= SMOOTH_BY_DEFAULT_BYTES and smooth_bound(4) == smooth_bound() // 4
    longest = smooth_bound() // default.smooth_bytes(_stub(frames=1))
    assert default.smooths(_stub(frames=longest))
    with pytest.warns(HJMWarning, match=f"stub: {longest + 1} frames: the backward pass"):
        assert not backward_pass([_stub(frames=10), _stub(frames=longest + 1)], default)
    assert backward_pass([_stub(frames=longest + 1)], resolve(smooth=True))
    assert backward_pass([_stub(frames=longest // 4)], default, at_once=4)
    with pytest.warns(HJMWarning, match="tracked forward only"):
        assert not backward_pass([_stub(frames=longest // 2)], default, at_once=4)


def test_dry_run_says_what_smoothing_keeps(tmp_path, scene_sequence, capsys):
    """`--dry-run --smooth` states the host memory the backward pass keeps: N (D + 1) floats
    per joint and frame and the priors, 9.9 KB a frame at N = 200 with three joints."""
    from test_io import make_folder

    from hjm_jax.app.cli import main

    frames, cam, truth = scene_sequence
    folder = make_folder(tmp_path / "seq", frames[:40], cam, truth[:40])
    assert main(["track", str(folder), "--dry-run", "--smooth"]) == 0
    out = capsys.readouterr().out
    want = 3 * (200 * 4 + 24) * 4 * 40 / 2**20
    assert (
        f"backward pass (--smooth): the particles of every frame kept on the host, {want:.1f} MiB"
        in out
    )
    assert main(["track", str(folder), "--dry-run"]) == 0
    assert "backward pass" not in capsys.readouterr().out
    # With keypoints beside the view it is on by default, and --no-smooth leaves it out.
    px, _ = project_points(cam, truth[:40])
    kp = np.zeros((40, 2, 3, 3), np.float32)
    kp[:, 0, :, :2], kp[:, 0, :, 2] = px, 0.9
    write_keypoints_csv(folder / "keypoints.csv", kp, "right")
    assert main(["track", str(folder), "--dry-run"]) == 0
    assert "backward pass (by default with keypoints; --no-smooth leaves it out): the " in (
        capsys.readouterr().out
    )
    assert main(["track", str(folder), "--dry-run", "--no-smooth"]) == 0
    assert "backward pass" not in capsys.readouterr().out
