"""hjm_jax: fast 3D arm tracking in calibrated video with the Hierarchy Joint Model filter.

The top level is the public API. Loading, validation and evaluation are NumPy-only; the
JAX core (`track`, `track_batch`) is imported on first use, so bad input is refused before
JAX starts.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

from hjm_jax.data.calibration import Camera
from hjm_jax.data.track import Track
from hjm_jax.errors import InputError
from hjm_jax.settings import (
    Appearance,
    Compile,
    Dynamics,
    Estimator,
    Histogram,
    Likelihood,
    Proposal,
    Recovery,
    Refinement,
    Regions,
    Resampling,
    Search,
    Settings,
    Term,
    Torso,
)

__version__ = "0.1.0"

# Imported on first use: the file layer and OpenCV (`load_*`, `Sequence`), the JAX core
# (`track*`). The core's own modules import this package without pulling in either.
_LAZY = {
    "Sequence": "hjm_jax.data.sequence",
    "load_sequence": "hjm_jax.data.sequence",
    "load_camera": "hjm_jax.data.camera_files",
    "evaluate": "hjm_jax.data.evaluation",
    "load_settings": "hjm_jax.settings_file",
    "track": "hjm_jax.tracking.api",
    "track_batch": "hjm_jax.tracking.api",
}

__all__ = [
    "Appearance",
    "Compile",
    "Camera",
    "Dynamics",
    "Estimator",
    "Histogram",
    "InputError",
    "Likelihood",
    "Proposal",
    "Recovery",
    "Refinement",
    "Regions",
    "Resampling",
    "Search",
    "Sequence",
    "Settings",
    "Term",
    "Torso",
    "Track",
    "__version__",
    "evaluate",
    "load_camera",
    "load_sequence",
    "load_settings",
    "track",
    "track_batch",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'hjm_jax' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
