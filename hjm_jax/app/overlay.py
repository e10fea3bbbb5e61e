"""Overlay video: the tracked arm (and the truth, when known) drawn over the input frames.

I/O side: NumPy and OpenCV. Views are tiled side by side; the video is written with OpenCV's
`mp4v` codec to a temporary file and renamed into place.
"""

from __future__ import annotations

import os

import numpy as np

from hjm_jax.data.calibration import Camera, project_points
from hjm_jax.data.files import atomic_path
from hjm_jax.data.opencv import cv2
from hjm_jax.errors import InputError

TRACK_COLOUR = (255, 60, 40)  # RGB
TRUTH_COLOUR = (40, 255, 80)


def draw_arm(
    image: np.ndarray, camera: Camera, pose: np.ndarray, colour, thickness: int = 2
) -> None:
    """Draw a pose's arms ((3, 3), or (6, 3) for both) on an RGB image in place: each arm's
    two bones and three joints."""
    px, visible = project_points(camera, np.asarray(pose, np.float64))
    pts = [tuple(int(round(v)) for v in p) for p in px]
    bones = [(a + s, a + s + 1) for s in range(0, len(pts), 3) for a in (0, 1)]
    for a, b in bones:
        if visible[a] and visible[b]:
            cv2.line(image, pts[a], pts[b], colour, thickness, cv2.LINE_AA)
    for p, ok in zip(pts, visible, strict=True):
        if ok:
            cv2.circle(image, p, thickness + 3, colour, -1, cv2.LINE_AA)


def overlay_frame(
    frames: np.ndarray,
    cameras: list[Camera],
    pose: np.ndarray,
    truth: np.ndarray | None,
    t: int,
) -> np.ndarray:
    """One overlay frame (RGB): every view with the arms drawn, tiled left to right."""
    tiles = []
    for v, cam in enumerate(cameras):
        w, h = cam.size
        img = np.ascontiguousarray(frames[v, :h, :w])
        if truth is not None:
            draw_arm(img, cam, truth, TRUTH_COLOUR, 1)
        draw_arm(img, cam, pose, TRACK_COLOUR, 2)
        tiles.append(img)
    height = max(t.shape[0] for t in tiles)
    tiles = [np.pad(t, ((0, height - t.shape[0]), (0, 0), (0, 0))) for t in tiles]
    out = np.concatenate(tiles, axis=1)
    text = f"frame {t}"
    if truth is not None:
        errors = np.linalg.norm(pose[2::3] - truth[2::3], axis=-1)  # each arm's wrist
        text += "  wrist error " + " / ".join(f"{e:.0f}" for e in errors) + " mm"
    cv2.putText(out, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def write_overlay(path: str | os.PathLike, seq, track, fps: float = 30.0) -> None:
    """Write the overlay video of `track` over `seq`'s frames, atomically."""
    writer = None
    with atomic_path(path, ".mp4") as tmp:
        try:
            for t, frames in enumerate(seq.iter_frames()):
                truth = None if seq.truth is None else seq.truth[t]
                img = overlay_frame(frames, seq.cameras, track.joints[t], truth, t)
                if writer is None:
                    h, w = img.shape[:2]
                    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
                    if not writer.isOpened():
                        raise InputError(f"{path}: cannot write an mp4v video here")
                writer.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        finally:
            if writer is not None:
                writer.release()
