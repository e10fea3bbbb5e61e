"""The cost budgets at N = 200 per joint, every default on: ms/frame and compilation, one
view and three, the seed's filter and the options of benchmarks/views.py beside the defaults,
measured in one process.

    python benchmarks/cost.py                  # every configuration
    python benchmarks/cost.py paper default    # those named

One chunk of 64 frames of a realistic rendered sequence on the device (decoding apart);
ms/frame is the median of 5 warm repeats, [min, max] beside it. Compile s is the first call
as a user meets it: in a fresh process, the first `hjm.track` of the sequence less a second
one (its decoding and frames), so tracing, lowering and XLA's compilation of the start and
chunk programs as the tracker pipelines them. Budgets: <= 5 ms/frame in one view, <= 16
with three, first call <= 5 s.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import jax
import keypoints as keypoint_benchmark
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
    "fast frames": _DEFAULT.replace(compile=hjm.Compile(fast_frames=True)),
    "views summed": _DEFAULT.replace(view_weighting="none"),
    "fixed proposal with image proposals (the former default)": _DEFAULT.replace(
        proposal="fixed", image_fraction=0.25
    ),
    "refine 3 steps": _DEFAULT.replace(refine_steps=3),
}


def measure(seq, settings, repeats=5):
    """[ms/frame per repeat] of one chunk, warm."""
    packed = np.concatenate([c[:n] for n, c in seq.packed_chunks(FRAMES)])
    _, once = chunk_timer(seq, packed, "hjm", 200, FRAMES, "tracked", settings)
    once()  # compiles
    return [1000 * once() / FRAMES for _ in range(repeats)]


def first_call(path: Path, name: str) -> float:
    """The first call's compilation (s) in a fresh process: configuration `name` on the
    sequence at `path`, its first `hjm.track` less its second."""
    run = subprocess.run(
        [sys.executable, __file__, "--first-call", str(path), name],
        capture_output=True,
        text=True,
        check=True,
    )
    return float(run.stdout.split()[-1])


def _first_call_here(path: str, name: str) -> None:
    seq = hjm.load_sequence(path)
    settings = CONFIGURATIONS.get(name, _DEFAULT)
    times = []
    for seed in (0, 1):
        t0 = time.perf_counter()
        hjm.track(seq, settings=settings, seed=seed)
        times.append(time.perf_counter() - t0)
    print(times[0] - times[1])


def main(names=()) -> None:
    """Every configuration, or those named; "keypoints" is the defaults on the same motion
    with simulated detections beside every view (the keypoint benchmark's renders)."""
    configs = {k: v for k, v in CONFIGURATIONS.items() if not names or k in names}
    root = suite.DEFAULT_ROOT
    for views in (1, 3):
        path = suite.render(root, "throw", 0, views, 180)
        runs = [(name, path, settings) for name, settings in configs.items()]
        if not names or "keypoints" in names:
            with_keypoints = keypoint_benchmark.render(
                keypoint_benchmark.ROOT, "throw", 0, views, 180
            )
            runs.append(("keypoints", with_keypoints, _DEFAULT))
        for name, path, settings in runs:
            seq = hjm.load_sequence(path)
            times = measure(seq, settings)
            compile_s = first_call(path, name)
            print(
                f"| {views} | {name} | {np.median(times):.2f} [{min(times):.2f}, {max(times):.2f}] "
                f"| {compile_s:.1f} |",
                flush=True,
            )


if __name__ == "__main__":
    if sys.argv[1:2] == ["--first-call"]:
        _first_call_here(*sys.argv[2:4])
        sys.exit()
    print(f"| views | settings | ms/frame | compile s |  ({jax.__version__}, {sys.platform})")
    print("|---|---|---|---|")
    main(sys.argv[1:])
