"""End to end on a rendered sequence: accuracy, determinism, chunking, no recompilation."""

import json

import numpy as np
import pytest
from helpers import count_compiles

import hjm_jax as hjm


@pytest.fixture(scope="module")
def seq(scene_sequence):
    frames, cam, truth = scene_sequence
    return hjm.Sequence.from_arrays(frames, cam, truth[0], truth)


def _wrist_error(track, truth):
    return hjm.evaluate(track, truth)["right_wrist"]["mean_3d"]


@pytest.mark.parametrize(
    "method,root,particles",
    [("hjm", "fixed", 100), ("naive", "fixed", 30), ("hjm", "tracked", 100)],
)
def test_filters_beat_the_do_nothing_track(seq, method, root, particles):
    truth = seq.truth
    still = np.broadcast_to(truth[0], truth.shape)
    baseline = _wrist_error(still, truth)
    assert baseline > 100.0  # the motion is large enough to mean something
    track = hjm.track(seq, particles=particles, method=method, root=root)
    assert track.joints.shape == truth.shape
    np.testing.assert_array_equal(track.joints[0], seq.init)
    err = _wrist_error(track, truth)
    assert err <= 0.5 * baseline, (err, baseline)
    if root == "fixed":
        np.testing.assert_allclose(
            track.joints[:, 0], np.broadcast_to(seq.init[0], truth[:, 0].shape)
        )
    # Bone lengths are kept (estimates are put back on the sphere).
    bones = np.linalg.norm(np.diff(track.joints, axis=1), axis=-1)
    np.testing.assert_allclose(bones, np.broadcast_to(bones[0], bones.shape), rtol=1e-4)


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
