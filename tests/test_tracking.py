"""End to end on rendered sequences: accuracy, determinism, chunking, no recompilation."""

import json

import jax
import numpy as np
import pytest
from helpers import count_compiles, program_events, rendered_sequence

import hjm_jax as hjm


@pytest.fixture(scope="module")
def seq(scene_sequence):
    frames, cam, truth = scene_sequence
    return hjm.Sequence.from_arrays(frames, cam, truth[0], truth)


def _error(track, truth, joint="right_wrist"):
    return hjm.evaluate(track, truth)[joint]["mean_3d"]


@pytest.fixture(scope="module")
def second(scene_sequence):
    """Another motion (swing seed 1), for bounds over more than one motion."""
    frames, cam, truth = rendered_sequence(48, seed=1)
    return hjm.Sequence.from_arrays(frames, cam, truth[0], truth)


# Mean 3D error bounds (mm) over the swing motions of seeds 0 and 1 and the filter seeds 0-2:
# (elbow mean, elbow worst, wrist mean, wrist worst). Measured once (2026-12-17), on what the
# test does not use: swing motions 2-4 and filter seeds 10-12, 9 tracks each, at the
# compilation each case runs at here (the exact ones at XLA's defaults): HJM fixed 12.9 /
# 15.2 / 27.4 / 36.0, HJM tracked 13.6 / 16.3 / 27.0 / 42.5, naive fixed (N=30) 11.7 / 14.9 /
# 26.2 / 36.8; the do-nothing track 104-115 (elbow), 181-195 (wrist). Bounds: 1.5 times those
# figures, rounded up, frozen (a worse default fails them; they are not re-measured to pass).
BOUNDS = {
    ("hjm", "fixed", 100): (20.0, 23.0, 42.0, 54.0),
    ("naive", "fixed", 30): (18.0, 23.0, 40.0, 56.0),
    ("hjm", "tracked", 100): (21.0, 25.0, 41.0, 64.0),
}
# One end-to-end track per filter runs in the pass at XLA's defaults, the package's own.
EXACT = {("naive", "fixed", 30), ("hjm", "tracked", 100)}
CASES = [pytest.param(*key, marks=[pytest.mark.exact] if key in EXACT else []) for key in BOUNDS]


@pytest.mark.parametrize("method,root,particles", CASES)
def test_accuracy_over_motions_and_seeds(seq, second, method, root, particles):
    errors = []
    for s in (seq, second):
        still = np.broadcast_to(s.truth[0], s.truth.shape)
        assert _error(still, s.truth, "right_elbow") > 100.0  # the motions mean something
        for seed in range(3):
            track = hjm.track(s, particles=particles, method=method, root=root, seed=seed)
            assert track.joints.shape == s.truth.shape
            np.testing.assert_array_equal(track.joints[0], s.init)
            if root == "fixed":
                np.testing.assert_allclose(
                    track.joints[:, 0], np.broadcast_to(s.init[0], s.truth[:, 0].shape)
                )
            # Bone lengths are kept (estimates are put back on the sphere).
            bones = np.linalg.norm(np.diff(track.joints, axis=1), axis=-1)
            np.testing.assert_allclose(bones, np.broadcast_to(bones[0], bones.shape), rtol=1e-4)
            errors.append([_error(track, s.truth, j) for j in ("right_elbow", "right_wrist")])
    errors = np.asarray(errors)
    elbow_mean, elbow_worst, wrist_mean, wrist_worst = BOUNDS[(method, root, particles)]
    assert errors[:, 0].mean() <= elbow_mean and errors[:, 0].max() <= elbow_worst, errors
    assert errors[:, 1].mean() <= wrist_mean and errors[:, 1].max() <= wrist_worst, errors


@pytest.mark.exact
def test_same_seed_same_csv_and_chunking_never_changes_it(seq, tmp_path):
    paths = []
    for i, chunk in enumerate((64, 64, 7)):
        track = hjm.track(seq, particles=50, root="fixed", seed=3, chunk_size=chunk)
        path = tmp_path / f"t{i}.csv"
        track.save(path)
        paths.append(path.read_bytes())
    assert paths[0] == paths[1]
    assert paths[0] == paths[2]
    other = hjm.track(seq, particles=50, root="fixed", seed=4)
    assert not np.array_equal(
        other.joints, hjm.track(seq, particles=50, root="fixed", seed=3).joints
    )


def test_no_recompilation_same_shapes_or_other_length(seq, scene_sequence):
    frames, cam, truth = scene_sequence
    hjm.track(seq, particles=40, root="fixed")  # compile once
    shorter = hjm.Sequence.from_arrays(frames[:21], cam, truth[0], truth[:21])
    with count_compiles() as n:
        hjm.track(seq, particles=40, root="fixed", seed=1)
        hjm.track(shorter, particles=40, root="fixed", seed=2)
    assert n[0] == 0


def test_the_first_track_lowers_each_program_once(seq):
    """The chunk program is traced from the start program's output shapes and compiled on a
    host thread while the start compiles and runs (`stream._OneDevice`); the track's own
    calls must then find both compiled. A chunk input whose shape, dtype or placement
    differed from what was compiled ahead would lower and compile the program again.
    (N = 37: programs no other test compiles.)"""
    with program_events() as events:
        first = hjm.track(seq, particles=37, root="tracked")
    assert events["lower"]["jit(start)"] == 1, events
    assert events["lower"]["jit(run_chunk)"] == 1, events
    assert events["compile"]["jit(run_chunk)"] <= 1, events  # 0: loaded from the cache
    with program_events() as events:
        again = hjm.track(seq, particles=37, root="tracked")
    assert not events["lower"] and not events["compile"], events
    np.testing.assert_array_equal(first.joints, again.joints)


def test_fast_frames_compiles_the_chunk_program_with_the_fusion_emitters(seq):
    """`Compile.fast_frames` runs the chunk program compiled with XLA's fusion emitters (the
    other of `programs.run_chunk_jit`'s two): a track as accurate as the default's (the
    bounds of test_accuracy_over_motions_and_seeds), rounded differently from it (so the
    option acts), the same track again on a second call."""
    from hjm_jax.tracking import programs

    fast = hjm.Settings(compile=hjm.Compile(fast_frames=True))
    emitters = programs.run_chunk_jit._jits.get(True)
    before = 0 if emitters is None else emitters._cache_size()
    got = hjm.track(seq, particles=100, root="fixed", settings=fast)
    assert programs.run_chunk_jit._jits[True]._cache_size() == before + 1
    assert programs.compiler_options(True)["xla_cpu_use_fusion_emitters"]
    plain = hjm.track(seq, particles=100, root="fixed")
    assert not np.array_equal(got.joints, plain.joints)
    elbow, wrist = (_error(got, seq.truth, j) for j in ("right_elbow", "right_wrist"))
    assert elbow <= 23.0 and wrist <= 54.0, (elbow, wrist)
    np.testing.assert_array_equal(
        hjm.track(seq, particles=100, root="fixed", settings=fast).joints, got.joints
    )


def test_compiler_options_this_jaxlib_does_not_know_are_left_out(monkeypatch):
    """The programs' XLA options are experimental flags: one that a jaxlib does not know
    would fail every compilation, so it is left out; those it knows are kept."""
    from hjm_jax.tracking import programs

    unknown = "xla_cpu_no_such_option_anywhere"
    assert not programs._known_options(((unknown, True),))
    assert not programs._known_options((("xla_cpu_use_fusion_emitters", False), (unknown, True)))
    assert programs._known_options((("xla_cpu_use_fusion_emitters", False),))
    assert set(programs.compiler_options(False)) == set(programs.COMPILER_OPTIONS)
    start = programs.compiler_options(False, start=True)
    assert start == {**programs.compiler_options(False), **programs.START_OPTIONS}
    # Among known ones, an unknown option is left out and the others kept.
    monkeypatch.setitem(programs.COMPILER_OPTIONS, unknown, True)
    programs.compiler_options.cache_clear()
    try:
        got = programs.compiler_options(False)
    finally:
        programs.compiler_options.cache_clear()
    assert unknown not in got and set(got) == set(programs.COMPILER_OPTIONS) - {unknown}


def test_the_sequence_key_is_prng_key_of_the_seed():
    """The key built on the host is `jax.random.PRNGKey(seed)` bit for bit over the seeds'
    range; another default PRNG implementation gets its own `PRNGKey`."""
    from hjm_jax.tracking import programs

    for seed in (0, 1, 7, 12345, 2**31 - 1, 2**31, 2**32 - 1):
        got = programs.sequence_key(seed)
        np.testing.assert_array_equal(got, jax.random.PRNGKey(seed), err_msg=str(seed))
        assert got.dtype == jax.random.PRNGKey(seed).dtype
    impl = jax.config.jax_default_prng_impl
    jax.config.update("jax_default_prng_impl", "rbg")
    try:
        np.testing.assert_array_equal(programs.sequence_key(5), jax.random.PRNGKey(5))
        assert programs.sequence_key(5).shape == (4,)
    finally:
        jax.config.update("jax_default_prng_impl", impl)


def test_info_diagnostics(seq, tmp_path):
    track = hjm.track(seq, particles=60, root="tracked")
    info = track.info
    t = seq.num_frames
    assert info["joints"] == ["right_shoulder", "right_elbow", "right_wrist"]
    for key in ("ess", "log_evidence", "similarity", "lost"):
        assert info[key].shape == (t, 3)
    assert np.all((info["ess"] >= 1) & (info["ess"] <= 60 + 1e-3))
    assert np.all(np.isfinite(info["log_evidence"]))
    assert np.all((info["similarity"] > 0) & (info["similarity"] <= 1 + 1e-6))
    assert not info["lost"].any()
    track.save_info(tmp_path / "info.json")
    data = json.loads((tmp_path / "info.json").read_text())
    assert data["particles"] == 60 and len(data["ess"]) == t


def test_track_refuses_bad_options(seq):
    with pytest.raises(hjm.InputError, match="--root fixed"):
        hjm.track(seq, particles=200, method="naive", root="tracked")
    with pytest.raises(hjm.InputError, match="--particles"):
        hjm.track(seq, particles=0)
    with pytest.raises(hjm.InputError, match="--method"):
        hjm.track(seq, method="kalman")
    with pytest.raises(hjm.InputError, match="GiB"):
        hjm.track(seq, particles=10**9)
