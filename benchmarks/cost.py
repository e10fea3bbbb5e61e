"""The cost budgets at N = 200 per joint, every default on: ms/frame and compilation, one
view and three, the seed's filter and the options of benchmarks/views.py beside the defaults,
measured in one process.

    python benchmarks/cost.py                  # every configuration
    python benchmarks/cost.py paper default    # those named

One chunk of 64 frames of a realistic rendered sequence on the device (decoding apart);
compile s is the first call (tracing and XLA, the start program and the chunk program);
ms/frame is the median of 5 warm repeats, [min, max] beside it. Budgets: <= 5 ms/frame in
one view, <= 16 with three, first call <= 5 s.
"""

from __future__ import annotations

import sys

import jax
import numpy as np
import suite
from run import chunk_timer

import hjm_jax as hjm

FRAMES = 64
_DEFAULT = hjm.Settings()
# The seed's filter, the defaults, and the options measured beside them (benchmarks/views.py).
CONFIGURATIONS = {
    "paper": hjm.Settings.paper(),
    "default": _DEFAULT,
    "views summed": _DEFAULT.replace(view_weighting="none"),
    "fixed proposal with image proposals (the former default)": _DEFAULT.replace(
        proposal="fixed", image_fraction=0.25
    ),
    "refine 3 steps": _DEFAULT.replace(refine_steps=3),
}


def measure(seq, settings, repeats=5):
    """(compile s, [ms/frame per repeat]): the first call's start program and first chunk,
    less one chunk's warm run time, and the warm repeats."""
    packed = np.concatenate([c[:n] for n, c in seq.packed_chunks(FRAMES)])
    start_s, once = chunk_timer(seq, packed, "hjm", 200, FRAMES, "tracked", settings)
    first = once()
    runs = [1000 * once() / FRAMES for _ in range(repeats)]
    return start_s + first - np.median(runs) * FRAMES / 1000, runs


def main(names=()) -> None:
    """Every configuration, or those named."""
    configs = {k: v for k, v in CONFIGURATIONS.items() if not names or k in names}
    root = suite.DEFAULT_ROOT
    for views in (1, 3):
        path = suite.render(root, "throw", 0, views, 180)
        seq = hjm.load_sequence(path)
        for name, settings in configs.items():
            compile_s, runs = measure(seq, settings)
            print(
                f"| {views} | {name} | {np.median(runs):.2f} [{min(runs):.2f}, {max(runs):.2f}] "
                f"| {compile_s:.1f} |",
                flush=True,
            )


if __name__ == "__main__":
    print(f"| views | settings | ms/frame | compile s |  ({jax.__version__}, {sys.platform})")
    print("|---|---|---|---|")
    main(sys.argv[1:])
