"""hjm_jax: fast 3D arm tracking in calibrated video with the Hierarchy Joint Model filter.

The top level is the public API. Loading, validation and evaluation are NumPy-only; the
JAX core (`track`, `track_batch`) is imported on first use, so bad input is refused before
JAX starts.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

from .calibration import Camera
from .errors import InputError
from .evaluation import evaluate
from .io import load_camera
from .sequence import Sequence, load_sequence
from .settings import Settings

__version__ = "0.1.0"

_LAZY = {
    "track": "hjm_jax.tracking",
    "Track": "hjm_jax.tracking",
    "track_batch": "hjm_jax.tracking",
}

__all__ = [
    "Camera",
    "InputError",
    "Sequence",
    "Settings",
    "Track",
    "__version__",
    "evaluate",
    "load_camera",
    "load_sequence",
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
