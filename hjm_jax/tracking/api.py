"""`track` and `track_batch`: sequences in, Tracks out. Options are validated here, once."""

from __future__ import annotations

from collections.abc import Callable

from hjm_jax.data.sequence import Sequence
from hjm_jax.data.track import Track
from hjm_jax.settings import Settings
from hjm_jax.tracking import stream
from hjm_jax.tracking.options import DEFAULT_CHUNK, RunOptions, check_positive_whole, resolve

__all__ = ["Track", "track", "track_batch", "track_with"]


def track(
    seq: Sequence,
    particles: int = 200,
    method: str = "hjm",
    root: str = "tracked",
    seed: int = 0,
    *,
    settings: Settings | None = None,
    chunk_size: int = DEFAULT_CHUNK,
    smooth: bool | None = None,
    progress: Callable[[int], None] | None = None,
) -> Track:
    """Track the arm of `seq` from its initial pose.

    Args:
        seq: a Sequence (`load_sequence` or `Sequence.from_arrays`).
        particles: N, particles per joint (the naive filter uses N^K whole-arm particles).
        method: "hjm" (the HJM filter) or "naive" (the joint-state particle filter).
        root: "tracked" (the shoulder has its own particles) or "fixed" (eq. 13).
        seed: PRNG seed; the key of frame t is fold_in(PRNGKey(seed), t).
        settings: filter settings (defaults: the seed's values).
        chunk_size: frames per scan; never changes the result, only memory and overhead.
        smooth: after the forward pass, the backward pass (the HJM filter's): every
            frame's estimate uses the frames after it too (`hjm_jax.filters.smoother`);
            `info["smoothed_ess"]` is its effective sample size. None (the default): where
            the sequence has keypoints, the one case it was measured to pay in
            (`RunOptions.smooths`); True or False: always, or never.
        progress: called with the number of frames done after each chunk.

    Returns:
        A Track with `joints` (T, 3, 3) mm and per-frame `info`.
    """
    options = resolve(
        particles, method, root, seed, settings, chunk_size, views=seq.num_views, smooth=smooth
    )
    return track_with(seq, options, progress)


def track_with(
    seq: Sequence, options: RunOptions, progress: Callable[[int], None] | None = None
) -> Track:
    """`track` with options already validated by `tracking.options.resolve`."""
    return stream.drive([seq], options, progress)[0]


def track_batch(
    seqs: list[Sequence],
    particles: int = 200,
    method: str = "hjm",
    root: str = "tracked",
    seed: int = 0,
    *,
    settings: Settings | None = None,
    chunk_size: int = DEFAULT_CHUNK,
    batch_size: int = 8,
    smooth: bool | None = None,
    progress: Callable[[int], None] | None = None,
) -> list[Track]:
    """Track many sequences together: `batch_size` at once, over all local devices.

    Every sequence uses `seed`; each track is bit-identical to `track` on that sequence
    alone (each device runs the single-sequence program).

    Why several programs at once rather than one wide one: on a CPU, XLA spreads one
    program over its thread pool but gains nothing from the second core at these sizes
    (one sequence runs as fast pinned to one core), and a wider program (a map over a
    batch axis) only adds copies; two or more programs at once use every core
    (docs/records/2026-12-14-batch-design.md). On accelerators, the threads overlap decoding.
    """
    seqs = list(seqs)
    if not seqs:
        return []
    check_positive_whole("--batch-size", batch_size)
    views = max(s.num_views for s in seqs)
    options = resolve(
        particles,
        method,
        root,
        seed,
        settings,
        chunk_size,
        views=views,
        at_once=batch_size,
        smooth=smooth,
    )
    return stream.run_streams(seqs, options, batch_size, progress)
