"""A tracked arm as data: joints, per-frame diagnostics and how it was made (NumPy only)."""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Track:
    """A tracked arm: joints (T, J, 3) mm in joint order (J = 3; 6 with `arm="both"`, the
    right arm's joints, then the left's), per-frame diagnostics in `info`.

    `info` holds, per frame and tracked joint (`info["joints"]` names them): `ess`, the
    effective sample size; `log_evidence`; `similarity`, the best particle's mean similarity
    of its factor's similarity terms; `lost`, whether the joint was flagged lost; `refined`,
    how far gradient refinement moved its estimate (mm; 0 with refinement off). With a
    tracked torso (`Torso.use`), `torso` (T, P, 3) mm: the torso's points init.json gave,
    `torso_points` naming them (the shoulders, `neck`, `pelvis`), where the torso places them.
    """

    joints: np.ndarray
    info: dict
    arm: str = "right"
    method: str = "hjm"
    root: str = "tracked"
    particles: int = 200
    seed: int = 0
    timing: dict = field(default_factory=dict)

    def save(self, path: str | os.PathLike) -> None:
        """Write SPEC's track CSV atomically."""
        from hjm_jax.data.files import write_joint_csv

        write_joint_csv(path, self.joints, self.arm)

    def save_info(self, path: str | os.PathLike) -> None:
        """Write the diagnostics as JSON atomically."""
        from hjm_jax.data.files import write_json

        write_json(path, self.info_json())

    def info_json(self) -> dict:
        return {
            "method": self.method,
            "root": self.root,
            "particles": self.particles,
            "seed": self.seed,
            **{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in self.info.items()},
        }
