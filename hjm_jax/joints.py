"""The arm's joints and which of them are tracked (NumPy only, imported before JAX)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

JOINTS = ("shoulder", "elbow", "wrist")
ARM_PARENTS = (-1, 0, 1)  # the chain shoulder -> elbow -> wrist
ROOTS = ("tracked", "fixed")
ARMS = ("right", "left", "both")


def sides(arm: str = "right") -> tuple[str, ...]:
    """The arms a sequence's `arm` names: ("right",), ("left",) or, for "both", the right
    arm then the left (the order of init.json's, truth.csv's and the track CSV's joints)."""
    return ("right", "left") if arm == "both" else (arm,)


def other_arm(arm: str) -> str:
    """The other side of a one-arm sequence's arm ("left" for "right", and back)."""
    return "left" if arm == "right" else "right"


def torso_names(arm: str = "right") -> tuple[str, ...]:
    """The torso's point slots for `arm` (`hjm_jax.body.torso`): the sequence's (first)
    arm's shoulder, the other shoulder, the neck, the pelvis."""
    first = sides(arm)[0]
    return (f"{first}_shoulder", f"{other_arm(first)}_shoulder", "neck", "pelvis")


def joint_names(arm: str = "right") -> tuple[str, ...]:
    """`right_shoulder, right_elbow, right_wrist` (or `left_...`; for "both" the right
    arm's three, then the left's)."""
    return tuple(f"{side}_{j}" for side in sides(arm) for j in JOINTS)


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
        """The tracked joints' names, each arm's in turn for "both"."""
        return [f"{side}_{JOINTS[a]}" for side in sides(arm) for a in self.tracked]

    def rows(self, arms: int = 1) -> list[int]:
        """Where the tracked joints sit in a pose of `arms` arms (3 rows an arm)."""
        return [3 * a + j for a in range(arms) for j in self.tracked]

    def full_pose(self, tracked: np.ndarray, init: np.ndarray) -> np.ndarray:
        """(..., 3A, 3) poses of A arms from (..., A*K, 3) tracked joints (each arm's K in
        turn); untracked ones from `init` (3A, 3)."""
        tracked = np.asarray(tracked)
        init = np.asarray(init, tracked.dtype)
        out = np.broadcast_to(init, (*tracked.shape[:-2], *init.shape)).copy()
        out[..., self.rows(init.shape[0] // 3), :] = tracked
        return out


def chain(root: str) -> Chain:
    """The tracked joints for `root="tracked"` (K = 3) or `root="fixed"` (K = 2)."""
    return Chain((0, 1, 2) if root == "tracked" else (1, 2))
