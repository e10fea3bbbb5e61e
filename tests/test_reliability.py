"""Reliability: a hidden arm is flagged, never produces NaN, and is found again."""

import numpy as np
import pytest
from helpers import cover_arm, rendered_sequence, rendered_views

import hjm_jax as hjm
from hjm_jax.calibration import project_points

HIDDEN = range(20, 30)


def hidden_arm_sequence(seed):
    """75 frames at 30 fps; for 10 frames a grey board covers the whole arm."""
    frames, cam, truth = rendered_sequence(75, seed=seed)
    frames = cover_arm(frames, cam, truth, HIDDEN)
    return hjm.Sequence.from_arrays(frames, cam, truth[0], truth), cam, truth


@pytest.mark.parametrize("seed", [1, 2])
def test_hidden_arm_is_flagged_and_recovered(seed):
    seq, cam, truth = hidden_arm_sequence(seed)
    track = hjm.track(seq, particles=100, root="tracked", seed=seed)
    assert np.all(np.isfinite(track.joints))
    lost = track.info["lost"].any(axis=1)
    assert not lost[:20].any()
    assert lost[list(HIDDEN)].sum() >= 8
    # Within 30 frames of the arm's return, the wrist's image error is back within 1.5x of
    # its level before (one view cannot promise the depth: a recovered arm may come back
    # mirrored in depth, with the same image).
    est, _ = project_points(cam, track.joints[:, 2])
    ref, _ = project_points(cam, truth[:, 2])
    err = np.linalg.norm(est - ref, axis=-1)
    before, after = err[5:20].mean(), err[50:60].mean()
    assert after <= 1.5 * before, (before, after)


@pytest.mark.parametrize("seed", [1, 2])
def test_hidden_arm_in_three_views_recovers_in_3d(seed):
    """Three views pin the depth, so the 3D wrist error itself must come back."""
    videos, cams, truth = rendered_views(75, seed, 3, hide=HIDDEN)
    seq = hjm.Sequence.from_arrays(videos, cams, truth[0], truth)
    track = hjm.track(seq, particles=100, root="tracked", seed=seed)
    assert np.all(np.isfinite(track.joints))
    lost = track.info["lost"].any(axis=1)
    assert not lost[:20].any() and lost[list(HIDDEN)].sum() >= 8
    err = np.linalg.norm(track.joints[:, 2] - truth[:, 2], axis=-1)
    before, after = err[5:20].mean(), err[50:60].mean()
    assert after <= 1.5 * before and after < 60.0, (before, after)
