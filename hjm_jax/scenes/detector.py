"""A 2D keypoint detector's errors, simulated: what `hjm synth --keypoints` writes.

Real detectors (OpenPose, RTMPose, MediaPipe) are not noisy the way a Gaussian is. Their
error is correlated from frame to frame (the same wrong blob for a while) and grows with
image speed (motion blur); now and then a joint lands on something else entirely
(outliers); they swap the left and right arms for runs of frames; they miss joints for
runs of frames, the wrist most; their confidence falls with the error, but not reliably;
and a second person in view is a second detection. This model does each of those, in
pixels scaled by the subject's apparent size (the forearm's mean length in the view), so a
small subject far away gets errors of a few pixels and a near one larger ones.

With the defaults, on the built-in realistic scenes (forearms 40-90 px long), the image
error is about 6-12 px mean and 4-7 px median, as held-out detector output of this kind.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class DetectorModel(NamedTuple):
    """The simulated detector (lengths are fractions of the forearm's apparent length).

    Attributes:
        std: the error's std per axis when still.
        speed_gain: extra std per pixel the joint moves in a frame (blur).
        correlation: the error's frame-to-frame correlation (AR(1)).
        outlier_rate: per joint and frame, the chance of landing anywhere within
            `outlier_reach` of the truth.
        swap_rate, swap_frames: per frame, the chance that a left/right swap of the whole
            arm begins, and its mean length in frames.
        miss_rate, miss_frames: per joint and frame, the chance that a run of misses begins
            (twice that for the wrist), and its mean length.
        second_person_rate, second_person_frames: the chance per frame that a second person
            comes into view, and how long they stay.
    """

    std: float = 0.13
    speed_gain: float = 0.15
    correlation: float = 0.85
    outlier_rate: float = 0.02
    outlier_reach: float = 2.0
    swap_rate: float = 0.006
    swap_frames: float = 12.0
    miss_rate: float = 0.008
    miss_frames: float = 6.0
    second_person_rate: float = 0.01
    second_person_frames: float = 40.0


def _runs(rng, num: int, rate: float, mean_length: float) -> np.ndarray:
    """(num,) bool: runs of True beginning with probability `rate` per frame, of
    geometric length with mean `mean_length`."""
    out = np.zeros(num, bool)
    t = 0
    while t < num:
        if rng.random() < rate:
            length = int(rng.geometric(1.0 / max(mean_length, 1.0)))
            out[t : t + length] = True
            t += length
        t += 1
    return out


def _noisy_arm(
    rng, uv: np.ndarray, scale: float, m: DetectorModel
) -> tuple[np.ndarray, np.ndarray]:
    """Detections (T, 3, 2) of one arm's true projections `uv` (T, 3, 2), and each one's
    error in px (T, 3)."""
    num = uv.shape[0]
    speed = np.zeros(uv.shape[:2])
    speed[1:] = np.linalg.norm(np.diff(uv, axis=0), axis=-1)
    std = m.std * scale + m.speed_gain * speed  # (T, 3)
    err = np.zeros(uv.shape)
    state = rng.normal(0.0, 1.0, uv.shape[1:])
    rho = m.correlation
    for t in range(num):
        state = rho * state + np.sqrt(1.0 - rho * rho) * rng.normal(0.0, 1.0, state.shape)
        err[t] = state * std[t][:, None]
    out = uv + err
    wild = rng.random(uv.shape[:2]) < m.outlier_rate
    angle = rng.uniform(0.0, 2.0 * np.pi, uv.shape[:2])
    reach = m.outlier_reach * scale * np.sqrt(rng.random(uv.shape[:2]))
    jump = np.stack([np.cos(angle), np.sin(angle)], -1) * reach[..., None]
    out = np.where(wild[..., None], uv + jump, out)
    return out, np.linalg.norm(out - uv, axis=-1)


def _confidence(rng, error: np.ndarray, scale: float) -> np.ndarray:
    """Confidence falling with the error (relative to the subject's size), with noise:
    a detector is often sure of a wrong joint."""
    c = 0.95 - 1.5 * error / scale + rng.normal(0.0, 0.08, error.shape)
    return np.clip(c, 0.05, 1.0)


def simulate(
    uv: np.ndarray,
    size: tuple[int, int],
    rng: np.random.Generator,
    model: DetectorModel | None = None,
) -> tuple[list[list[np.ndarray]], np.ndarray]:
    """Detections of one view from the true projections `uv` (T, 2, 3, 2) of the
    sequence's arm and the other arm, in an image of `size` (width, height).

    Returns per frame a list of people, each (2, 3, 3): this arm and the other arm's
    [u, v, conf] (conf 0: missed; joints outside the image are missed), and per frame the
    index of the subject in that list (a second person may come first).
    """
    m = model or DetectorModel()
    num = uv.shape[0]
    forearm = np.linalg.norm(uv[:, 0, 2] - uv[:, 0, 1], axis=-1)
    seen = np.all(np.abs(uv[:, 0, 1:]) < 5e3, axis=(-1, -2))  # both ends in front
    scale = max(float(np.mean(forearm[seen])) if seen.any() else 10.0, 10.0)
    arms = []
    for a in range(2):
        det, err = _noisy_arm(rng, uv[:, a], scale, m)
        conf = _confidence(rng, err, scale)
        arms.append(np.concatenate([det, conf[..., None]], -1))
    people = np.stack(arms, 1)  # (T, 2, 3, 3)
    swapped = _runs(rng, num, m.swap_rate, m.swap_frames)
    people[swapped] = people[swapped][:, ::-1]
    for a in range(2):
        for j in range(3):
            rate = m.miss_rate * (2.0 if j == 2 else 1.0)
            missed = _runs(rng, num, rate, m.miss_frames)
            people[missed, a, j] = 0.0
    w, h = size
    u, v = people[..., 0], people[..., 1]
    outside = (u < 0) | (u > w - 1) | (v < 0) | (v > h - 1)
    people[outside] = 0.0
    second = _runs(rng, num, m.second_person_rate, m.second_person_frames)
    shift = rng.choice([-1.0, 1.0]) * rng.uniform(2.5, 4.0) * scale
    out, subject = [], np.zeros(num, int)
    for t in range(num):
        frame = [people[t]]
        if second[t]:
            other = people[t].copy()
            seen = other[..., 2] > 0
            other[..., 0] += shift
            other[..., :2] += rng.normal(0.0, m.std * scale, other[..., :2].shape)
            other[~seen] = 0.0
            at = int(rng.integers(0, 2))
            frame.insert(at, other)
            subject[t] = 1 - at
        out.append(frame)
    return out, subject
