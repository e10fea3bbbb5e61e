"""Reliability: a hidden arm is flagged, never produces NaN, and is found again."""

import numpy as np
from helpers import cover_arm, rendered_sequence, rendered_views

import hjm_jax as hjm
from hjm_jax.data.calibration import project_points

HIDDEN = range(20, 30)


def hidden_arm_sequence(seed):
    """75 frames at 30 fps; for 10 frames a grey board covers the whole arm."""
    frames, cam, truth = rendered_sequence(75, seed=seed)
    frames = cover_arm(frames, cam, truth, HIDDEN)
    return hjm.Sequence.from_arrays(frames, cam, truth[0], truth), cam, truth


# Seeds fixed in advance; recovery is a rate over them. Measured over seeds 1-10 (N=100, root
# tracked): one view recovered its image error in 5 of 10 (2 of seeds 1-6), three views their
# 3D error in 6 of 10 (4 of seeds 1-6); every seed flagged >= 9 of the 10 hidden frames and
# nothing before. Bounds: about half the measured rate, so a change has to make recovery
# clearly rarer to fail them.
SEEDS = range(1, 7)


def _flagged_only_while_hidden(track):
    assert np.all(np.isfinite(track.joints))
    lost = track.info["lost"].any(axis=1)
    assert not lost[:20].any()
    assert lost[list(HIDDEN)].sum() >= 8


def test_hidden_arm_is_flagged_and_often_recovered_in_one_view():
    recovered = 0
    for seed in SEEDS:
        seq, cam, truth = hidden_arm_sequence(seed)
        track = hjm.track(seq, particles=100, root="tracked", seed=seed)
        _flagged_only_while_hidden(track)
        # Recovered: the wrist's image error 20-30 frames after the arm's return is back
        # within 1.5x of its level before (one view cannot promise the depth: a recovered
        # arm may come back mirrored in depth, with the same image).
        est, _ = project_points(cam, track.joints[:, 2])
        ref, _ = project_points(cam, truth[:, 2])
        err = np.linalg.norm(est - ref, axis=-1)
        recovered += err[50:60].mean() <= 1.5 * err[5:20].mean()
    assert recovered >= 1, recovered


def test_hidden_arm_in_three_views_is_flagged_and_often_recovered_in_3d():
    """Three views pin the depth, so the 3D wrist error itself comes back."""
    recovered = 0
    for seed in SEEDS:
        videos, cams, truth = rendered_views(75, seed, 3, hide=HIDDEN)
        seq = hjm.Sequence.from_arrays(videos, cams, truth[0], truth)
        track = hjm.track(seq, particles=100, root="tracked", seed=seed)
        _flagged_only_while_hidden(track)
        err = np.linalg.norm(track.joints[:, 2] - truth[:, 2], axis=-1)
        before, after = err[5:20].mean(), err[50:60].mean()
        recovered += after <= 1.5 * before and after < 60.0
    assert recovered >= 2, recovered
