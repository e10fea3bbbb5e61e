"""The arm's joints: names, parents and bone lengths (NumPy only, imported before JAX)."""

from __future__ import annotations

import numpy as np

JOINTS = ("shoulder", "elbow", "wrist")


def joint_names(arm: str = "right") -> tuple[str, str, str]:
    """`right_shoulder, right_elbow, right_wrist` (or `left_...`)."""
    return tuple(f"{arm}_{j}" for j in JOINTS)


def bone_lengths(pose: np.ndarray) -> np.ndarray:
    """(2,) upper-arm and forearm lengths (mm) of a (3, 3) pose."""
    pose = np.asarray(pose, np.float64)
    return np.linalg.norm(pose[1:] - pose[:-1], axis=-1)
