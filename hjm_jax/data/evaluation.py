"""Accuracy: the seed's eqs. (14)-(15) per joint and axis, 3D error, camera axes, pixels.

NumPy only. Frame 0 is the given pose, so statistics run over frames 1..T-1 and divide by
T - 1 (the seed divides by T).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hjm_jax.data.calibration import Camera, as_camera, project_points, to_camera_frame
from hjm_jax.errors import InputError
from hjm_jax.joints import joint_names


def _mean_std(abs_err: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (14) Mean = sum |e| / n and eq. (15) Std = sqrt(sum (|e| - Mean)^2 / n)."""
    mean = abs_err.mean(axis=0)
    std = np.sqrt(((abs_err - mean) ** 2).mean(axis=0))
    return mean, std


def _joints(x: Any, what: str, count: int) -> np.ndarray:
    joints = getattr(x, "joints", x)
    arr = np.asarray(joints, np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (count, 3):
        raise InputError(f"{what}: must be (T, {count}, 3) joints, got shape {list(arr.shape)}")
    return arr


def evaluate(
    track: Any, truth: Any, camera: Camera | dict | None = None, arm: str | None = None
) -> dict:
    """The numbers of `hjm eval`, as a dict shaped like its JSON.

    Args:
        track: a Track (or (T, J, 3) array) of estimates, mm.
        truth: (T, J, 3) ground truth, mm (a Sequence's `truth`).
        camera: optional view; adds per-axis errors in its frame and the 2D pixel error.
        arm: "right", "left" or "both" (J = 6: the right arm's joints, then the left's);
            defaults to the track's arm, else "right".

    Returns:
        {joint: {"mean": [x, y, z], "std": [...], "mean_3d": e}, ...} and, with a camera,
        "camera": {joint: {"mean", "std"}} and "image": {joint: {"mean_px", "std_px"}}.
    """
    if truth is None:
        raise InputError("truth: this sequence has no ground truth (truth.csv)")
    arm = arm or getattr(track, "arm", None) or "right"
    names = joint_names(arm)
    est = _joints(track, "track", len(names))
    ref = _joints(truth, "truth", len(names))
    if est.shape != ref.shape:
        raise InputError(f"track has {est.shape[0]} frames but truth has {ref.shape[0]}")
    if est.shape[0] < 2:
        raise InputError("track: need at least 2 frames to evaluate (frame 0 is the given pose)")
    est, ref = est[1:], ref[1:]
    out: dict[str, Any] = {}
    err = np.abs(est - ref)
    mean, std = _mean_std(err)
    dist3 = np.linalg.norm(est - ref, axis=-1).mean(axis=0)
    for j, name in enumerate(names):
        out[name] = {"mean": mean[j].tolist(), "std": std[j].tolist(), "mean_3d": float(dist3[j])}
    if camera is not None:
        cam = as_camera(camera)
        c_err = np.abs(to_camera_frame(cam, est) - to_camera_frame(cam, ref))
        c_mean, c_std = _mean_std(c_err)
        out["camera"] = {
            name: {"mean": c_mean[j].tolist(), "std": c_std[j].tolist()}
            for j, name in enumerate(names)
        }
        px_est, _ = project_points(cam, est)
        px_ref, _ = project_points(cam, ref)
        px = np.linalg.norm(px_est - px_ref, axis=-1)
        out["image"] = {
            name: {"mean_px": float(px[:, j].mean()), "std_px": float(px[:, j].std())}
            for j, name in enumerate(names)
        }
    return out


def format_table(result: dict, arm: str = "right") -> str:
    """A plain-text table of an `evaluate` result: per joint and axis Mean / Std (mm)."""
    lines = [f"{'joint':<16}{'axis':<6}{'mean mm':>10}{'std mm':>10}"]
    for name in joint_names(arm):
        r = result[name]
        for a, axis in enumerate("xyz"):
            lines.append(f"{name:<16}{axis:<6}{r['mean'][a]:>10.2f}{r['std'][a]:>10.2f}")
        lines.append(f"{name:<16}{'3d':<6}{r['mean_3d']:>10.2f}")
    if "camera" in result:
        lines.append("camera frame (x, y in the image plane, z along the view):")
        for name in joint_names(arm):
            r = result["camera"][name]
            for a, axis in enumerate("xyz"):
                lines.append(f"{name:<16}{axis:<6}{r['mean'][a]:>10.2f}{r['std'][a]:>10.2f}")
        lines.append(f"{'image error':<22}{'mean px':>10}{'std px':>10}")
        for name in joint_names(arm):
            r = result["image"][name]
            lines.append(f"{name:<22}{r['mean_px']:>10.2f}{r['std_px']:>10.2f}")
    return "\n".join(lines)
