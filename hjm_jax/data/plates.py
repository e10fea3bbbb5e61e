"""Background plates for static cameras: what each view shows with nobody in front of it.

Read off the whole recording: per view, the per-pixel median of frames spread evenly across
it. A moving arm covers any one pixel in few of them, so the median is the background even
behind a slow arm. A camera that moved has no plate: if the sampled frames disagree with
their median over much of the image, the view's plate is refused (the track goes on
without it), and the reason said.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from hjm_jax.data.sequence import Sequence

# Frames sampled across the recording, and the moved-camera test's thresholds.
SAMPLES = 25
TOLERANCE = 30  # a pixel differs from the plate by more than this in some channel (0-255)
MOVED_AREA = 0.25  # ...over more than this share of the image in one sampled frame
MOVED_FRAMES = 0.1  # ...in more than this share of the sampled frames: the camera moved


class Plates(NamedTuple):
    """Per view: the plate (H, W, 3) uint8 RGB (zeros where refused), whether it is usable,
    and why not ("" when it is)."""

    images: np.ndarray  # (V, H, W, 3) uint8, views zero-padded as the sequence's frames
    ok: np.ndarray  # (V,) bool
    reasons: tuple[str, ...]


def sample_indices(num_frames: int, samples: int = SAMPLES) -> np.ndarray:
    """`samples` frame indices spread evenly over the recording (all of a shorter one)."""
    return np.unique(np.linspace(0, num_frames - 1, min(samples, num_frames)).round().astype(int))


def median_plate(frames: np.ndarray) -> np.ndarray:
    """(S, ..., 3) uint8 frames -> their per-pixel, per-channel median, uint8."""
    return np.median(frames, axis=0).round().astype(np.uint8)


def moved_share(frames: np.ndarray, plate: np.ndarray, tolerance: int = TOLERANCE) -> np.ndarray:
    """(S,) per sampled frame, the share of its pixels that differ from `plate` by more than
    `tolerance` in some channel."""
    diff = np.abs(frames.astype(np.int16) - plate.astype(np.int16)).max(-1)
    return (diff > tolerance).reshape(len(frames), -1).mean(-1)


def plate_of_view(frames: np.ndarray) -> tuple[np.ndarray, bool, str]:
    """One view's (plate, usable, reason) from its sampled frames (S, H, W, 3)."""
    plate = median_plate(frames)
    share = moved_share(frames, plate)
    moved = np.mean(share > MOVED_AREA)
    if len(frames) < 3:
        return np.zeros_like(plate), False, f"only {len(frames)} frames to take it from"
    if moved > MOVED_FRAMES:
        return (
            np.zeros_like(plate),
            False,
            f"the camera moved ({100 * moved:.0f}% of the sampled frames differ from their "
            f"median over more than {100 * MOVED_AREA:.0f}% of the image)",
        )
    return plate, True, ""


def background_plates(seq: Sequence, samples: int = SAMPLES) -> Plates:
    """Every view's plate from `samples` frames spread over `seq` (one pass over its frames)."""
    wanted = set(sample_indices(seq.num_frames, samples).tolist())
    picked = [f for t, f in enumerate(seq.iter_frames()) if t in wanted]
    frames = np.stack(picked)  # (S, V, H, W, 3)
    views = [plate_of_view(frames[:, v]) for v in range(frames.shape[1])]
    return Plates(
        np.stack([p for p, _, _ in views]),
        np.array([ok for _, ok, _ in views]),
        tuple(r for _, _, r in views),
    )


def pack(images: np.ndarray) -> np.ndarray:
    """(..., H, W, 3) uint8 RGB -> (..., H, W) uint32 packed as the frames are (R, G, B, A
    bytes in memory order, A = 255)."""
    rgba = np.concatenate([images, np.full(images.shape[:-1] + (1,), 255, np.uint8)], -1)
    return np.ascontiguousarray(rgba).view(np.uint32)[..., 0]
