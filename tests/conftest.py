"""Strict by default: strict dtype promotion, the package's own warnings as errors (pyproject)."""

import os

os.environ.setdefault("OPENCV_LOG_LEVEL", "OFF")

import tempfile  # noqa: E402

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_dtype_promotion", "strict")

# The command lines the tests start in subprocesses keep JAX's persistent compilation cache in
# a temporary folder of this run (shared by them), never in the user's home. Set after JAX is
# imported, so this process itself keeps no persistent cache (its compile counts stay exact).
_CACHE = tempfile.TemporaryDirectory(prefix="hjm-test-jax-cache-")
os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE.name


@pytest.fixture(scope="session")
def scene_sequence():
    """A short rendered sequence with truth: textured arm, textured background (session-wide)."""
    from helpers import rendered_sequence

    return rendered_sequence()
