"""The cost budgets at N = 200 per joint, every default on: ms/frame and compilation, one
view and three, the seed's filter beside the defaults, measured in one process.

    python benchmarks/cost.py

One chunk of 64 frames of a realistic rendered sequence on the device (decoding apart);
compile s is the first call (tracing and XLA, the start program and the chunk program);
ms/frame is the median of 5 warm repeats, [min, max] beside it. Budgets: <= 5 ms/frame in
one view, <= 16 with three, first call <= 5 s.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import suite

import hjm_jax as hjm
from hjm_jax.arm import projection
from hjm_jax.tracking import programs
from hjm_jax.tracking.options import resolve

FRAMES = 64


def measure(seq, settings, repeats=5):
    options = resolve(200, "hjm", "tracked", settings=settings, views=seq.num_views)
    static = programs.Static(options.settings.static(), "hjm", options.chain, 200)
    packed = np.concatenate([c[:n] for n, c in seq.packed_chunks(FRAMES)])
    t0 = time.perf_counter()
    scene, state0 = programs.start_jit(
        jnp.asarray(packed[0]),
        projection.stack(seq.cameras),
        jnp.asarray(seq.init, jnp.float32),
        jnp.asarray(seq.view_weights, jnp.float32),
        options.settings.traced(),
        static=static,
    )
    jax.block_until_ready(state0)
    start_s = time.perf_counter() - t0
    chunk = jnp.asarray(packed[1 : 1 + FRAMES])
    ts = jnp.arange(1, 1 + FRAMES, dtype=jnp.int32)
    valid = jnp.ones(FRAMES, bool)

    def once():
        state = jax.tree.map(jnp.copy, state0)
        jax.block_until_ready(state)
        t0 = time.perf_counter()
        out = programs.run_chunk_jit(
            jax.random.PRNGKey(0), state, chunk, ts, valid, scene, static=static
        )
        jax.block_until_ready(out)
        return time.perf_counter() - t0

    first = once()
    runs = [1000 * once() / FRAMES for _ in range(repeats)]
    return start_s + first - np.median(runs) * FRAMES / 1000, runs


def main() -> None:
    root = Path(tempfile.gettempdir()) / "hjm-suite"
    for views in (1, 3):
        path = suite.render(root, "throw", 0, views, 180)
        seq = hjm.load_sequence(path)
        for name, settings in (("paper", hjm.Settings.paper()), ("default", hjm.Settings())):
            compile_s, runs = measure(seq, settings)
            print(
                f"| {views} | {name} | {np.median(runs):.2f} [{min(runs):.2f}, {max(runs):.2f}] "
                f"| {compile_s:.1f} |",
                flush=True,
            )


if __name__ == "__main__":
    print(f"| views | settings | ms/frame | compile s |  ({jax.__version__}, {sys.platform})")
    print("|---|---|---|---|")
    main()
