"""Strict by default: strict dtype promotion, the package's own warnings as errors (pyproject)."""

import os

os.environ.setdefault("OPENCV_LOG_LEVEL", "OFF")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture(scope="session")
def scene_sequence():
    """A short rendered sequence with truth: textured arm, textured background (session-wide)."""
    from helpers import rendered_sequence

    return rendered_sequence()
