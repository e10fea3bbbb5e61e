"""Strict by default: strict dtype promotion, the package's own warnings as errors (pyproject).
Two passes (README, Tests): the tests marked `exact` (results compared bit for bit, and an
end-to-end track per filter) at the package's own compilation, XLA's defaults,
`HJM_TEST_XLA_DEFAULTS=1 python -m pytest -m exact`; every other test compiled for a short
compilation (below), `python -m pytest`, which leaves the exact ones to that pass."""

import os

os.environ.setdefault("OPENCV_LOG_LEVEL", "OFF")

# Most of the suite's time is XLA compiling programs that differ from test to test. The tests
# (and the command lines they start, which inherit the variable) compile with LLVM at -O1 and
# without XLA's CPU fusion emitters: the same programs in about a third of the compilation
# time, the frames about as fast, results the same up to last-bit rounding (measured:
# docs/testing.md). The package compiles its programs at XLA's defaults but for the fusion
# emitters (`tracking.programs.COMPILER_OPTIONS`); HJM_TEST_XLA_DEFAULTS=1 tests with that.
TEST_XLA_FLAGS = "--xla_backend_optimization_level=1 --xla_cpu_use_fusion_emitters=false"
XLA_DEFAULTS = bool(os.environ.get("HJM_TEST_XLA_DEFAULTS"))
if not XLA_DEFAULTS:
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()

import tempfile  # noqa: E402

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_dtype_promotion", "strict")

# The tests and the command lines they start keep JAX's persistent compilation cache in a
# temporary folder of this run, never in the user's home: a program one worker (or
# subprocess) compiled, another loads. `helpers.count_compiles` counts a program loaded from
# it as a compilation, so the no-recompilation tests still see every one.
_CACHE = tempfile.TemporaryDirectory(prefix="hjm-test-jax-cache-")
os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE.name
jax.config.update("jax_compilation_cache_dir", _CACHE.name)


@pytest.fixture(scope="session")
def scene_sequence():
    """A short rendered sequence with truth: textured arm, textured background (session-wide)."""
    from helpers import rendered_sequence

    return rendered_sequence()


# The modules whose tests take longest (a minute or more each: rendering many sequences,
# several processes), handed to the workers first so that no worker is left with one of them
# while the other has finished: the order tests run in, not what they check.
FIRST = ("test_reliability", "test_own_recording", "test_views", "test_benchmarks")


def pytest_collection_modifyitems(config, items):
    """Without XLA's defaults the exact tests are deselected (not skipped): the flags above
    could change what they compare, and they run in the pass at the package's compilation.
    The longest modules first."""
    if not XLA_DEFAULTS:
        exact = [item for item in items if item.get_closest_marker("exact")]
        if exact:
            config.hook.pytest_deselected(items=exact)
            items[:] = [item for item in items if not item.get_closest_marker("exact")]
    items.sort(key=lambda item: item.module.__name__ not in FIRST)


def pytest_report_header(config):
    if XLA_DEFAULTS:
        return "compiled at XLA's defaults (HJM_TEST_XLA_DEFAULTS=1), the package's own"
    return (
        f"compiled with {TEST_XLA_FLAGS}; the tests marked exact are deselected here and run "
        "at XLA's defaults: HJM_TEST_XLA_DEFAULTS=1 python -m pytest -m exact"
    )
