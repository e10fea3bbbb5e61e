"""Strict by default: strict dtype promotion, the package's own warnings as errors (pyproject).
Programs compiled for a short compilation (below)."""

import os

os.environ.setdefault("OPENCV_LOG_LEVEL", "OFF")

# Most of the suite's time is XLA compiling programs that differ from test to test. The tests
# (and the command lines they start, which inherit the variable) compile with LLVM at -O1 and
# without XLA's CPU fusion emitters: the same programs in about a third of the compilation
# time, the frames about as fast, results the same up to last-bit rounding (measured:
# README, Tests). The package keeps XLA's defaults; HJM_TEST_XLA_DEFAULTS=1 tests with them.
TEST_XLA_FLAGS = "--xla_backend_optimization_level=1 --xla_cpu_use_fusion_emitters=false"
if not os.environ.get("HJM_TEST_XLA_DEFAULTS"):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()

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
