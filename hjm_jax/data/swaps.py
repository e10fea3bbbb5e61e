"""A detector's left/right swaps untangled over time, view by view, before tracking.

Detectors swap a person's left and right arms for runs of frames. Frame by frame a swap is
hard to see from one view (either labelling puts an arm where an arm is); over time it is
not: at the frame a run starts, each arm's detections jump to where the other arm was.

Per view, a hidden Markov chain says in each frame where the subject is — in one of the
frame's person slots (free to change from frame to frame: detectors list people in any
order), or undetected — and whether the detector has their arms swapped. A frame that shows the
subject is scored by how well its labelled detections continue those of the last frame
that showed them (a heavy-tailed cost of each joint's move, against a far move: `_cost`),
across up to `MAX_GAP` frames of misses; swap runs are rare to start and short-lived
(a two-state chain, its labels held while the subject is undetected); the initial pose
stands for a frame shown two frames before frame 0. Where the posterior says more likely
than not that a slot holds the subject swapped, its arms are relabelled. Forward-backward
in log space, NumPy, at the data edge
(docs/records/2026-12-25-swaps-untangled-in-time.md).
"""

from __future__ import annotations

import numpy as np

# A joint's move between consecutive frames (px) at which its cost is log 2 above a still
# joint's; heavy-tailed (log1p of the squared ratio), so a fast limb is not read as a
# swap. Across a gap of g frames, g times this.
MOVE_PX = 10.0
# A joint seen in both frames scores its move against one of this many MOVE_PX: a shorter
# move is evidence for the labelling (the same joint, moved), a longer one against it; a
# joint seen in one frame only is no evidence. (Scored against a still joint instead, an
# undetected subject would beat every detected one, whose joints never stand quite still.)
FAR_MOVES = 3.0
# Frames of misses across which the subject's last detections are still compared.
MAX_GAP = 8
# The initial pose stands for a frame this many frames before frame 0 (compared with
# frame 0 at ANCHOR_FRAMES * MOVE_PX: it may come from clicks).
ANCHOR_FRAMES = 2
# Per frame: the chance a swap run starts, and that one ends (mean run 12 frames).
SWAP_START = 0.006
SWAP_END = 1.0 / 12.0
# Frames whose factors are computed at once.
CHUNK = 256


def swap_posterior(kp: np.ndarray, anchor: np.ndarray, max_gap: int = MAX_GAP) -> np.ndarray:
    """Per frame and person slot, the posterior that the slot holds the subject with the
    arms swapped: (T, P) from keypoints (T, P, 2, 3, 3) [u, v, conf] and `anchor` (2, 3, 3),
    the initial pose's arms in this view as detections (confidence 0 where unknown)."""
    kp = np.asarray(kp, np.float64)
    # Slots past the last one that ever detects someone hold no one: left out (the cost
    # grows with the square of the slots).
    used = np.flatnonzero(np.any(kp[..., 2] > 0, axis=(0, 2, 3)))
    out = np.zeros(kp.shape[:2])
    if used.size:
        out[:, : used[-1] + 1] = _posterior(kp[:, : used[-1] + 1], anchor, max_gap)
    return out


def _posterior(kp: np.ndarray, anchor: np.ndarray, max_gap: int) -> np.ndarray:
    """`swap_posterior` of slots that each detect someone somewhere."""
    num_frames, people = kp.shape[:2]
    ages = max_gap + 1  # frames since the subject was last seen, minus one; the last: "long"
    # Detections by frame, with the anchor ANCHOR_FRAMES before frame 0 (slot 0) and
    # nothing before it: frame t is row t + ages.
    ext = np.zeros((num_frames + ages, people, 2, 3, 3))
    ext[ages:] = kp
    ext[ages - ANCHOR_FRAMES, 0] = anchor
    step = _label_steps(ages)
    # The state before frame 0: last seen ANCHOR_FRAMES - 1 frames before frame -1, at the
    # anchor's slot, not swapped. States are (slot, age, label).
    alpha = np.full((people, ages, 2), -np.inf)
    alpha[0, ANCHOR_FRAMES - 1, 0] = 0.0
    alphas = np.empty((num_frames, people, ages, 2))
    for lo in range(0, num_frames, CHUNK):
        factors = _factors(ext, range(lo, min(lo + CHUNK, num_frames)), step)
        for t, f in enumerate(factors, lo):
            seen = _logsumexp(alpha[:, :, :, None, None] + f, axis=(0, 1, 2))  # (p, l)
            alpha = _aged(alpha)
            alpha[:, 0] = seen
            alphas[t] = alpha = alpha - _logsumexp(alpha)
    beta = np.zeros((people, ages, 2))
    post = np.empty_like(alphas)
    for hi in range(num_frames, 0, -CHUNK):
        lo = max(hi - CHUNK, 0)
        factors = _factors(ext, range(lo, hi), step)
        for t in range(hi - 1, lo - 1, -1):
            post[t] = alphas[t] + beta
            f = factors[t - lo]
            seen = _logsumexp(f + beta[None, None, None, :, 0], axis=(3, 4))  # (q, a, k)
            unseen = np.concatenate([beta[:, 1:], beta[:, -1:]], axis=1)
            beta = np.logaddexp(seen, unseen)
            beta = beta - _logsumexp(beta)
    post = np.exp(post - _logsumexp(post, axis=(1, 2, 3), keepdims=True))
    return post[:, :, 0, 1]


def untangle_in_time(kp: np.ndarray, anchor: np.ndarray, max_gap: int = MAX_GAP) -> np.ndarray:
    """A view's keypoints (T, P, 2, 3, 3) with each person slot's arms swapped back where
    `swap_posterior` says more likely than not that it holds the subject, swapped; as given
    where the file has one arm."""
    out = np.array(kp, copy=True)
    if not np.any(kp[:, :, 1, :, 2] > 0):
        # One arm in the file: a swap moves it to the other arm's empty slot, which
        # continuity cannot weigh (nothing there to continue); the keypoint term's nearer-
        # of-two handles what swaps there are.
        return out
    swapped = swap_posterior(kp, anchor, max_gap) > 0.5
    out[swapped] = out[swapped][:, ::-1]
    return out


def _label_steps(ages: int) -> np.ndarray:
    """(ages, 2, 2) log probabilities of the label g = 1 .. ages frames on."""
    one = np.array([[1 - SWAP_START, SWAP_START], [SWAP_END, 1 - SWAP_END]])
    return np.log(np.stack([np.linalg.matrix_power(one, g) for g in range(1, ages + 1)]))


def _labelled(kp: np.ndarray) -> np.ndarray:
    """(..., P, 2, 3, 3) -> (..., P, 2, 2, 3, 3): each slot's arms as given (label 0) or
    swapped (1)."""
    return np.stack([kp, kp[..., ::-1, :, :]], axis=-4)


def _cost(a: np.ndarray, b: np.ndarray, scale) -> np.ndarray:
    """Summed over the arms' joints seen in both, how badly detections `b` (..., 2, 3, 3)
    continue `a` (broadcast alike; `scale` px broadcast over the leading axes):
    log1p(d^2 / scale^2) - log1p(FAR_MOVES^2), below 0 for a move shorter than FAR_MOVES
    scales."""
    both = (a[..., 2] > 0) & (b[..., 2] > 0)
    d2 = np.sum((a[..., :2] - b[..., :2]) ** 2, -1) / np.square(scale)[..., None, None]
    return np.sum(np.where(both, np.log1p(d2) - np.log1p(FAR_MOVES**2), 0.0), axis=(-2, -1))


def _aged(alpha: np.ndarray) -> np.ndarray:
    """(slot, age, label) log weights one frame on with the subject undetected: each age
    one older, the last kept (age 0 left empty, -inf)."""
    out = np.full_like(alpha, -np.inf)
    out[:, 1:] = alpha[:, :-1]
    out[:, -1] = np.logaddexp(out[:, -1], alpha[:, -1])
    return out


def _factors(ext: np.ndarray, frames: range, step: np.ndarray) -> np.ndarray:
    """(len(frames), q, a, k, p, l) log factors from state (slot q, age a, label k) of frame
    t - 1 to the subject seen in slot p of frame t with label l: the label's a + 1 frame
    step and the continuity cost from frame t - 1 - a's slot q (none from the last age;
    -inf where slot p detects no one). Which slot holds the subject is free to change:
    slots are no identities (detectors list people in any order), continuity is."""
    ages = step.shape[0]
    t = np.asarray(frames)
    now = _labelled(ext[t + ages])  # (n, p, l, 2, 3, 3)
    rows = t[:, None] + ages - 1 - np.arange(ages)  # frame t - 1 - a: (n, a)
    before = np.swapaxes(ext[rows], 1, 2)  # (n, q, a, 2, 3, 3), as given
    scale = MOVE_PX * np.arange(1, ages + 1)[None, None, :, None, None]
    given = _cost(before[:, :, :, None, None], now[:, None, None], scale)  # (n, q, a, p, l)
    # Swapping both frames' arms leaves every move alike: label k to l costs as 0 to l ^ k.
    cost = np.stack([given, given[..., ::-1]], axis=3)  # (n, q, a, k, p, l)
    cost[:, :, -1] = 0.0  # seen too long ago to compare
    out = step[None, None, :, :, None, :] - cost  # (n, q, a, k, p, l)
    seen = np.any(ext[t + ages, ..., 2] > 0, axis=(2, 3))  # (n, p)
    return np.where(seen[:, None, None, None, :, None], out, -np.inf)


def _logsumexp(x: np.ndarray, axis=None, keepdims: bool = False) -> np.ndarray:
    """log(sum(exp(x))) over `axis`, -inf where every term is (scipy's costs 0.2 ms a call,
    twenty times the arithmetic at these sizes)."""
    top = np.max(x, axis=axis, keepdims=True)
    top = np.where(np.isfinite(top), top, 0.0)
    with np.errstate(divide="ignore"):
        out = np.log(np.sum(np.exp(x - top), axis=axis, keepdims=True)) + top
    return out if keepdims else np.squeeze(out, axis=axis)
