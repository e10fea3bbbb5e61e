"""The arm's joints and which of them are tracked (NumPy only, imported before JAX)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

JOINTS = ("shoulder", "elbow", "wrist")
ARM_PARENTS = (-1, 0, 1)  # the chain shoulder -> elbow -> wrist
ROOTS = ("tracked", "fixed")


def joint_names(arm: str = "right") -> tuple[str, str, str]:
    """`right_shoulder, right_elbow, right_wrist` (or `left_...`)."""
    return tuple(f"{arm}_{j}" for j in JOINTS)


class Chain(NamedTuple):
    """The tracked part of the arm: `tracked` lists arm joints top-down (0 shoulder, 1
    elbow, 2 wrist). With `root="fixed"` the shoulder stays at its initial position (the
    seed's eq. 13) and only the elbow and wrist have particles."""

    tracked: tuple[int, ...]

    @property
    def root_tracked(self) -> bool:
        return self.tracked[0] == 0

    @property
    def root(self) -> str:
        return "tracked" if self.root_tracked else "fixed"

    @property
    def parents(self) -> tuple[int, ...]:
        """Each tracked joint's parent as an index into `tracked`, -1 for the chain root."""
        return tuple(self.index(ARM_PARENTS[a]) for a in self.tracked)

    def index(self, arm_joint: int) -> int:
        """Position of an arm joint among the tracked ones, -1 if it is not tracked."""
        return self.tracked.index(arm_joint) if arm_joint in self.tracked else -1

    def names(self, arm: str = "right") -> list[str]:
        names = joint_names(arm)
        return [names[a] for a in self.tracked]

    def full_pose(self, tracked: np.ndarray, init: np.ndarray) -> np.ndarray:
        """(..., 3, 3) arm poses from (..., K, 3) tracked joints; untracked ones from `init`."""
        tracked = np.asarray(tracked)
        out = np.broadcast_to(np.asarray(init, tracked.dtype), (*tracked.shape[:-2], 3, 3)).copy()
        out[..., list(self.tracked), :] = tracked
        return out


def chain(root: str) -> Chain:
    """The tracked joints for `root="tracked"` (K = 3) or `root="fixed"` (K = 2)."""
    return Chain((0, 1, 2) if root == "tracked" else (1, 2))
