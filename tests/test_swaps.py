"""A detector's left/right swaps untangled over time (`hjm_jax.data.swaps`): the posterior
against brute force over every path, and swap runs found in detector-like detections."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from hjm_jax.data import swaps


def _path_score(kp, anchor, path, max_gap) -> float:
    """log of a path's unnormalised probability, from the model's definition, joint by
    joint in plain Python. A path says per frame None (the subject undetected) or the
    (slot, label) showing them; each frame showing them continues the last one that did
    (the anchor, unswapped, ANCHOR_FRAMES before frame 0), g frames before: the label's
    g-frame step (at most max_gap + 1) and, for g <= max_gap, each joint's move at scale
    g MOVE_PX against FAR_MOVES of them."""
    one = np.array([[1 - swaps.SWAP_START, swaps.SWAP_START], [swaps.SWAP_END, 1 - swaps.SWAP_END]])
    far = math.log1p(swaps.FAR_MOVES**2)
    last, last_arms, last_label = -swaps.ANCHOR_FRAMES, anchor, 0
    score = 0.0
    for t, z in enumerate(path):
        if z is None:
            continue
        p, label = z
        arms = kp[t, p, ::-1] if label else kp[t, p]
        g = t - last
        score += math.log(np.linalg.matrix_power(one, min(g, max_gap + 1))[last_label, label])
        if g <= max_gap:
            for arm, joint in itertools.product(range(2), range(3)):
                a, b = last_arms[arm, joint], arms[arm, joint]
                if a[2] > 0 and b[2] > 0:
                    d2 = (a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2
                    score -= math.log1p(d2 / (g * swaps.MOVE_PX) ** 2) - far
        last, last_arms, last_label = t, arms, label
    return score


def test_the_swap_posterior_matches_brute_force_over_every_path():
    """Five frames of two person slots, every path of the subject through them (up to
    3125), 12 random cases with misses, empty slots, frames with nobody and swaps, gaps
    longer than `max_gap` (2 here) among them: each frame's and slot's posterior of "the
    subject, swapped" is the brute-force sum over paths to 1e-9."""
    rng = np.random.default_rng(0)
    frames, people, max_gap = 5, 2, 2
    for _ in range(12):
        base = rng.uniform(100, 400, (2, 3, 2))
        kp = np.zeros((frames, people, 2, 3, 3))
        kp[..., :2] = base + rng.normal(0, 12, (frames, people, 2, 3, 2))
        kp[..., 2] = rng.uniform(0.2, 1.0, (frames, people, 2, 3))
        kp[rng.random((frames, people, 2, 3)) < 0.2, 2] = 0.0
        kp[rng.random((frames, people)) < 0.3] = 0.0  # an empty slot
        flip = rng.random((frames, people)) < 0.3
        kp[flip] = kp[flip][:, ::-1]
        anchor = np.concatenate([base, np.ones((2, 3, 1))], -1)
        anchor[1, rng.integers(3), 2] = 0.0  # a joint the initial pose does not say
        shown = [[p for p in range(people) if kp[t, p, ..., 2].any()] for t in range(frames)]
        choices = [[None] + [(p, label) for p in ps for label in (0, 1)] for ps in shown]
        paths = list(itertools.product(*choices))
        scores = np.array([_path_score(kp, anchor, p, max_gap) for p in paths])
        weights = np.exp(scores - scores.max())
        weights /= weights.sum()
        want = np.zeros((frames, people))
        for path, w in zip(paths, weights, strict=True):
            for t, z in enumerate(path):
                if z is not None and z[1]:
                    want[t, z[0]] += w
        got = swaps.swap_posterior(kp, anchor, max_gap)
        np.testing.assert_allclose(got, want, atol=1e-9)


def _detector(rng, frames=240):
    """Two arms' joints wandering around the image (the body's velocity a random walk, each
    joint's own swing beside it: detections move 6 px a frame at the median, up to about
    20), seen by a detector: 3 px noise, a tenth of the joints missed, runs of frames with
    both arms missed, swap runs (start 1 %, 4-30 frames), and in a sixth of the frames a
    second person (the subject mirrored, 120-250 px to the side) listed first. Returns
    (keypoints (T, 4, 2, 3, 3), anchor (2, 3, 3), swapped (T,) bool, subject's slot (T,))."""
    speed = np.clip(np.cumsum(rng.normal(0, 0.5, (frames, 1, 1, 2)), 0), -6, 6)
    body = np.array([320.0, 180.0]) + 100 * np.sin(np.cumsum(speed, 0) / 100)  # (T, 1, 1, 2)
    arm = np.array([[-30.0, 0.0], [30.0, 0.0]])[None, :, None]  # (1, 2, 1, 2)
    joint = np.array([[0.0, 0.0], [8.0, 35.0], [12.0, 70.0]])[None, None]  # (1, 1, 3, 2)
    reach = np.array([0.0, 0.6, 1.0])[None, None, :, None]
    swing = np.cumsum(rng.normal(0, 1.5, (frames, 2, 3, 2)), 0) * reach
    pose = body + arm + joint + 25 * np.tanh(swing / 25)
    kp = np.zeros((frames, 4, 2, 3, 3))
    swapped = np.zeros(frames, bool)
    t = 0
    while t < frames:
        if t > 10 and rng.random() < 0.01:
            n = int(rng.integers(4, 31))
            swapped[t : t + n] = True
            t += n
        t += 1
    seen = pose + rng.normal(0, 3, pose.shape)
    dets = np.concatenate([seen, np.ones(pose.shape[:-1] + (1,))], -1)
    dets[..., 2] = rng.uniform(0.4, 1.0, pose.shape[:-1])
    dets[rng.random(pose.shape[:-1]) < 0.1] = 0.0
    for start in np.flatnonzero(rng.random(frames) < 0.01):
        dets[start : start + int(rng.integers(2, 8))] = 0.0
    dets[swapped] = dets[swapped][:, ::-1]
    slot = np.zeros(frames, int)
    second = rng.random(frames) < 1 / 6
    slot[second] = 1
    kp[np.arange(frames), slot] = dets
    shift = rng.uniform(120, 250) * rng.choice([-1, 1])
    other = pose[second][:, ::-1] + [shift, 0.0] + rng.normal(0, 3, pose[second].shape)
    kp[second, 0] = np.concatenate([other, np.full(other.shape[:-1] + (1,), 0.8)], -1)
    anchor = np.concatenate([pose[0], np.ones((2, 3, 1))], -1)
    return kp, anchor, swapped, slot


# Measured over generator seeds 0-19 (2026-12-25): the subject's labelling right in 99.2-
# 100 % of the frames that detect them (as given: 64-100 %, swap runs and all); frames
# relabelled that were not swapped: none. The bounds: the worst less two points (about five
# frames of 240), and three false relabellings a sequence.
RIGHT_SHARE = 0.97
FALSE_RELABELLINGS = 3


@pytest.mark.parametrize("seed", range(20))
def test_swap_runs_are_found_in_detector_like_detections(seed):
    """A sequence of `_detector`: after `untangle_in_time` the subject's slot holds its arms
    in the right order in at least RIGHT_SHARE of the frames where it has a detection, at
    most FALSE_RELABELLINGS frames are relabelled that were right, and the other person's
    slots are untouched where they are far from the subject."""
    kp, anchor, swapped, slot = _detector(np.random.default_rng(seed))
    got = swaps.untangle_in_time(kp, anchor)
    frames = np.arange(len(kp))
    seen = kp[frames, slot, ..., 2].sum((1, 2)) > 0
    flipped = ~np.all(got[frames, slot] == kp[frames, slot], axis=(1, 2, 3))
    right = flipped == swapped
    assert right[seen].mean() >= RIGHT_SHARE, (right[seen].mean(), (~swapped[seen]).mean())
    assert np.sum(flipped & ~swapped & seen) <= FALSE_RELABELLINGS
    others = np.ones(kp.shape[:2], bool)
    others[frames, slot] = False
    np.testing.assert_array_equal(got[others], kp[others])


@pytest.mark.parametrize("seed", range(10))
def test_without_swaps_the_detections_come_back_as_given(seed):
    """`_detector`'s sequences with the swap runs undone and, for frames 100-139, the
    other arm missed: nothing is relabelled. A file of one arm comes back as given."""
    kp, anchor, swapped, _ = _detector(np.random.default_rng(seed))
    kp[swapped] = kp[swapped][:, :, ::-1]  # every slot's runs undone: none left
    kp[100:140, :, 1] = 0.0
    np.testing.assert_array_equal(swaps.untangle_in_time(kp, anchor), kp)
    one = kp.copy()
    one[:, :, 1] = 0.0
    np.testing.assert_array_equal(swaps.untangle_in_time(one, anchor), one)
