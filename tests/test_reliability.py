"""Reliability: a hidden arm is flagged, never produces NaN, and is found again."""

import numpy as np
from helpers import cover_arm, rendered_sequence, rendered_views

import hjm_jax as hjm
from hjm_jax.data.calibration import project_points

HIDDEN = range(20, 30)
AFTER = slice(50, 60)  # 20-30 frames after the arm's return

# Recovery is a rate over seeds fixed in advance (1-10); its bounds were measured once, on
# seeds 101-112 that the tests do not use (2026-12-17, N = 100, shoulder tracked, the
# defaults): the wrist's image error over frames 50-60 with one view was 0.8-1.8 px in 11 of
# 12 seeds (34 px in the other), the do-nothing track's 14-54 px; the wrist's 3D error with
# three views 5-46 mm in 12 of 12, the do-nothing track's 99-374 mm. Recovered: below 5 px
# (one view: it cannot promise the depth, a recovered arm may come back mirrored in it with
# the same image) or 60 mm (three views), bounds well above the recovered seeds' and well
# below every do-nothing figure; the rate needed, 6 of 10, about two thirds of the measured
# one. The do-nothing track, scored alike on the same seeds, must fail it.
SEEDS = range(1, 11)
RECOVERED_PX, RECOVERED_MM, NEEDED = 5.0, 60.0, 6


def _flagged_only_while_hidden(track):
    assert np.all(np.isfinite(track.joints))
    lost = track.info["lost"].any(axis=1)
    assert not lost[:20].any()
    assert lost[list(HIDDEN)].sum() >= 8


def _image_error(cam, joints, truth):
    est, _ = project_points(cam, joints[:, 2])
    ref, _ = project_points(cam, truth[:, 2])
    return np.linalg.norm(est - ref, axis=-1)


def test_hidden_arm_is_flagged_and_recovered_in_one_view():
    recovered, still_recovered = 0, 0
    for seed in SEEDS:
        frames, cam, truth = rendered_sequence(75, seed=seed)
        frames = cover_arm(frames, cam, truth, HIDDEN)
        seq = hjm.Sequence.from_arrays(frames, cam, truth[0], truth)
        track = hjm.track(seq, particles=100, root="tracked", seed=seed)
        _flagged_only_while_hidden(track)
        recovered += _image_error(cam, track.joints, truth)[AFTER].mean() < RECOVERED_PX
        still = np.broadcast_to(truth[0], truth.shape)
        still_recovered += _image_error(cam, still, truth)[AFTER].mean() < RECOVERED_PX
    assert recovered >= NEEDED > still_recovered, (recovered, still_recovered)


def test_hidden_arm_in_three_views_is_flagged_and_recovered_in_3d():
    """Three views pin the depth, so the 3D wrist error itself comes back."""
    recovered, still_recovered = 0, 0
    for seed in SEEDS:
        videos, cams, truth = rendered_views(75, seed, 3, hide=HIDDEN, scale=0.5)
        seq = hjm.Sequence.from_arrays(videos, cams, truth[0], truth)
        track = hjm.track(seq, particles=100, root="tracked", seed=seed)
        _flagged_only_while_hidden(track)
        error = np.linalg.norm(track.joints[:, 2] - truth[:, 2], axis=-1)
        recovered += error[AFTER].mean() < RECOVERED_MM
        still = np.linalg.norm(truth[0, 2] - truth[:, 2], axis=-1)
        still_recovered += still[AFTER].mean() < RECOVERED_MM
    assert recovered >= NEEDED > still_recovered, (recovered, still_recovered)
