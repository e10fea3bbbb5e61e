"""`track`: a sequence in, a Track out. Streams frames to the jitted filters in fixed chunks.

The frame loop is one `lax.scan` per chunk of `chunk_size` frames; the last chunk is padded
(and masked), so neither the video's length nor the chunking changes what is compiled or
what comes out. The key of frame t is `fold_in(key, t)`.
"""

from __future__ import annotations

import functools
import itertools
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from . import _cv
from . import camera as camera_lib
from .arm import (
    Scene,
    likelihood_weights,
    make_arm_model,
    reference_histograms,
    root_scale_tril,
    similarity_of,
)
from .base import Recovery, scan_frames
from .hjm_filter import make_hjm_filter
from .io import write_joint_csv, write_json
from .joints import joint_names
from .naive_filter import make_naive_filter
from .options import check_memory, check_options, check_positive_whole, num_tracked
from .sequence import Sequence, aligned_empty
from .settings import Settings

DEFAULT_CHUNK = 64


@dataclass
class Track:
    """A tracked arm: joints (T, 3, 3) mm in joint order, per-frame diagnostics in `info`."""

    joints: np.ndarray
    info: dict
    arm: str = "right"
    method: str = "hjm"
    root: str = "tracked"
    particles: int = 200
    seed: int = 0
    timing: dict = field(default_factory=dict)

    def save(self, path: str | os.PathLike) -> None:
        """Write SPEC's track CSV atomically."""
        write_joint_csv(path, self.joints, self.arm)

    def save_info(self, path: str | os.PathLike) -> None:
        """Write the diagnostics as JSON atomically."""
        write_json(path, self.info_json())

    def info_json(self) -> dict:
        return {
            "method": self.method,
            "root": self.root,
            "particles": self.particles,
            "seed": self.seed,
            **{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in self.info.items()},
        }


def _make_filter(scene: Scene, settings: Settings, method: str, root: str, num_particles: int):
    model = make_arm_model(scene, settings, root=root)
    make = make_hjm_filter if method == "hjm" else make_naive_filter
    n = num_particles if method == "hjm" else num_particles ** len(model.parents)
    recovery = Recovery(
        after=settings.lost_frames,
        growth=settings.spread_growth,
        max_spread=settings.max_spread,
        decay=settings.spread_decay,
    )
    return make(
        model,
        num_particles=n,
        resampler=settings.resampler,
        resample_threshold=settings.resample_threshold,
        recovery=recovery,
    )


_STATIC = ("settings", "method", "root", "num_particles")


def _start_one(frame0, cameras, pose, *, settings, method, root, num_particles):
    """Scene (references from frame 0 and the given pose) and the filter's initial state."""
    pose = pose.astype(jnp.float32)
    scene = Scene(
        cameras=cameras,
        references=reference_histograms(settings, frame0, cameras, pose),
        bones=jnp.linalg.norm(pose[1:] - pose[:-1], axis=-1),
        shoulder=pose[0],
        root_scale=root_scale_tril(settings, cameras.R[0]),
    )
    filt = _make_filter(scene, settings, method, root, num_particles)
    first = 0 if root == "tracked" else 1
    return scene, filt.init(jax.random.PRNGKey(0), pose[first:])


def _chunk_one(
    key, state, frames, frame_indices, valid, scene, *, settings, method, root, num_particles
):
    """Filter one chunk of packed frames (C, V, H, W) in one scan."""
    filt = _make_filter(scene, settings, method, root, num_particles)
    return scan_frames(filt.step, key, state, frames, frame_indices, valid)


_start = jax.jit(_start_one, static_argnames=_STATIC)
_run_chunk = jax.jit(_chunk_one, static_argnames=_STATIC, donate_argnames=("state",))


def _mesh():
    from jax.sharding import Mesh

    return Mesh(np.array(jax.local_devices()), ("batch",))


# Over several devices, each device runs the single-sequence program on its own sequence
# (`shard_map`), rather than one `vmap`ped program over the batch: a vmapped program
# reduces over particles in another order, and a particle filter amplifies last-bit
# differences into different random paths (measured: tracks 10-60 mm apart at batch 8).
@functools.partial(jax.jit, static_argnames=_STATIC, donate_argnames=("state",))
def _run_chunk_batch(key, state, frames, frame_indices, valid, scene, **static):
    """`_chunk_one` over a leading batch axis of sequences, one per local device."""
    from jax.sharding import PartitionSpec

    def per_device(*args):
        one = jax.tree.map(lambda a: a[0], args)
        return jax.tree.map(lambda a: a[None], _chunk_one(*one, **static))

    spec = PartitionSpec("batch")
    return jax.shard_map(per_device, mesh=_mesh(), in_specs=spec, out_specs=spec)(
        key, state, frames, frame_indices, valid, scene
    )


def _check_common(particles, method, root, seed, settings, chunk_size, views, at_once=1):
    """Validated settings and particle count; memory checked for `at_once` sequences."""
    settings = (settings or Settings()).validate()
    particles = check_options(particles, method, root, seed)
    check_positive_whole("chunk_size", chunk_size)
    check_memory(particles * at_once, method, root, settings, views)
    return settings, particles


def track(
    seq: Sequence,
    particles: int = 200,
    method: str = "hjm",
    root: str = "tracked",
    seed: int = 0,
    *,
    settings: Settings | None = None,
    chunk_size: int = DEFAULT_CHUNK,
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
        progress: called with the number of frames done after each chunk.

    Returns:
        A Track with `joints` (T, 3, 3) mm and per-frame `info`.
    """
    settings, particles = _check_common(
        particles, method, root, seed, settings, chunk_size, seq.num_views
    )
    static = dict(settings=settings, method=method, root=root, num_particles=particles)
    return _drive([seq], seed, static, chunk_size, progress, batched=False)[0]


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
    progress: Callable[[int], None] | None = None,
) -> list[Track]:
    """Track many sequences together: `batch_size` at once, over all local devices.

    Sequences with the same number of views and padded frame size are grouped; a group is
    cut into programs of one sequence per local device (padded with masked empty entries,
    lengths padded and masked, cameras and poses batched as arrays, the batch axis sharded
    over a device Mesh), and `batch_size` / devices such programs (at most two per CPU core)
    run at once, each driven from its own host thread. Every sequence uses `seed`; each
    track is bit-identical to `track` on that sequence alone (each device runs the
    single-sequence program).

    Why several programs at once rather than one wide one: on a CPU, XLA spreads one
    program over its thread pool but gains nothing from the second core at these sizes
    (one sequence runs as fast pinned to one core), and a wider program (a map over a
    batch axis) only adds copies; two or more programs at once use every core (measured:
    README, benchmarks/batch.py). On accelerators, the threads overlap decoding.
    """
    seqs = list(seqs)
    if not seqs:
        return []
    check_positive_whole("--batch-size", batch_size)
    views = max(s.num_views for s in seqs)
    settings, particles = _check_common(
        particles, method, root, seed, settings, chunk_size, views, at_once=batch_size
    )
    static = dict(settings=settings, method=method, root=root, num_particles=particles)
    width = jax.local_device_count()  # sequences per program: one per device
    groups: dict[tuple, list[int]] = {}
    for i, s in enumerate(seqs):
        groups.setdefault((s.num_views, s.padded_shape), []).append(i)
    jobs = [m[i : i + width] for m in groups.values() for i in range(0, len(m), width)]
    lock, stop = threading.Lock(), threading.Event()

    def report(n: int) -> None:
        with lock:
            progress(n)

    def run(part: list[int]) -> list[Track]:
        batch = [seqs[i] for i in part] + [None] * (width - len(part))
        try:
            if stop.is_set():
                raise _Stopped
            return _drive(
                batch, seed, static, chunk_size, progress and report, batched=width > 1, stop=stop
            )
        except BaseException:
            stop.set()  # the other streams stop at their next chunk
            raise

    out: list[Track | None] = [None] * len(seqs)
    # More than two host threads a core only contend (measured: batch 8 on 2 cores, 1.44x
    # one by one with 8 threads, 1.49-1.53x with 2-4).
    streams = min(-(-batch_size // width), 2 * usable_cores(), len(jobs))
    with ThreadPoolExecutor(streams, thread_name_prefix="hjm-stream") as pool:
        futures = [pool.submit(run, part) for part in jobs]
        try:
            for part, fut in zip(jobs, futures, strict=True):
                for i, tr in zip(part, fut.result(), strict=True):
                    out[i] = tr
        except _Stopped:
            wait(futures)  # raise the error that stopped the others
            errors = [e for e in map(_error, futures) if e and not isinstance(e, _Stopped)]
            raise errors[0] from None
        except BaseException:  # Ctrl-C included: stop the streams before leaving
            stop.set()
            raise
    return out


def usable_cores() -> int:
    """The CPU cores this process may run on (its affinity where the OS has one)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _error(future) -> BaseException | None:
    return None if future.cancelled() else future.exception()


class _Stopped(Exception):
    """A stream stopped early because another one failed or was interrupted."""


def _sharding(batched: bool):
    """The batch axis over all local devices (None: unbatched, nothing to place)."""
    if not batched:
        return None
    from jax.sharding import NamedSharding, PartitionSpec

    return NamedSharding(_mesh(), PartitionSpec("batch"))


def _drive(seqs, seed, static, chunk_size, progress, *, batched, stop=None):
    """Run sequences (None = empty padding entry) through the filter, chunk by chunk.

    Unbatched, `seqs` holds one sequence and the single-sequence programs run; batched,
    every array gains a leading batch axis, sharded one sequence per local device.
    """
    real = [s for s in seqs if s is not None]
    lead = real[0]
    num, views, (height, width) = len(seqs), lead.num_views, lead.padded_shape
    readers = [s.reader() if s is not None else None for s in seqs]
    first = 0 if static["root"] == "tracked" else 1
    sharding = _sharding(batched)
    place = (lambda x: jax.device_put(x, sharding)) if sharding is not None else jax.device_put
    timing = {"decode_s": 0.0, "filter_s": 0.0}

    # Chunk buffers are reused in turn: fresh ones cost a page fault per 4 KiB (measured
    # 0.36 ms a 640x480 frame, more than converting it). A buffer is refilled only after
    # the chunk that read it has been collected, two chunks later.
    ring = itertools.cycle(
        [aligned_empty((num, chunk_size, views, height, width), np.uint32) for _ in range(2)]
    )

    def read(buf):
        """(counts per entry, `buf` (num, n, V, H, W)) filled with the next n frames."""
        t0 = time.perf_counter()
        counts = []
        with _cv.single_threaded():
            for b, r in enumerate(readers):
                if r is None:
                    buf[b] = 0
                    counts.append(0)
                else:
                    counts.append(r.read(buf[b]))
        timing["decode_s"] += time.perf_counter() - t0
        return np.array(counts), buf

    _, frame0 = read(aligned_empty((num, 1, views, height, width), np.uint32))
    for b, s in enumerate(seqs):
        if s is None:
            frame0[b] = frame0[0]  # padding entries run on a copy of a real one, masked out
    cameras = [camera_lib.stack((s or lead).cameras) for s in seqs]
    poses = np.stack([(s or lead).init for s in seqs]).astype(np.float32)
    key = jax.random.PRNGKey(seed)
    t0 = time.perf_counter()
    if batched:
        # Each sequence starts through the single-sequence program (references, initial
        # state), so its scene is bit-identical to tracking it alone; the chunks are mapped.
        starts = [
            _start(jax.device_put(frame0[b, 0]), cameras[b], jnp.asarray(poses[b]), **static)
            for b in range(num)
        ]
        scene, state = jax.tree.map(lambda *a: place(jnp.stack(a)), *starts)
        keys = place(jnp.stack([key] * num))
    else:
        scene, state = _start(
            jax.device_put(frame0[0, 0]), cameras[0], jnp.asarray(poses[0]), **static
        )
        keys = key
    jax.block_until_ready(state)
    timing["filter_s"] += time.perf_counter() - t0
    if progress:
        progress(len(real))
    lengths = np.array([s.num_frames if s is not None else 0 for s in seqs])
    estimates, infos = [], []
    done = 1
    # Dispatch is asynchronous: the next chunk is decoded while this one computes, and a
    # chunk's results are fetched only once the next one has been dispatched.
    pending = None

    def collect(pending):
        n, est, info = pending
        est, info = jax.device_get((est, info))
        estimates.append(est)
        infos.append(info)
        if progress:
            progress(n)

    while done < lengths.max():
        if stop is not None and stop.is_set():
            raise _Stopped
        counts, frames = read(next(ring))
        t0 = time.perf_counter()
        ts = np.broadcast_to(np.arange(done, done + chunk_size, dtype=np.int32), (num, chunk_size))
        valid = np.arange(chunk_size)[None, :] < counts[:, None]
        if batched:
            state, (est, info) = _run_chunk_batch(
                keys,
                state,
                place(frames),
                place(np.ascontiguousarray(ts)),
                place(valid),
                scene,
                **static,
            )
        else:
            state, (est, info) = _run_chunk(
                keys, state, jax.device_put(frames[0]), ts[0], valid[0], scene, **static
            )
            est, info = est[None], jax.tree.map(lambda a: a[None], info)
        if pending is not None:
            collect(pending)
        pending = (int(counts.sum()), est, info)
        timing["filter_s"] += time.perf_counter() - t0
        done += chunk_size
    if pending is not None:
        t0 = time.perf_counter()
        collect(pending)
        timing["filter_s"] += time.perf_counter() - t0
    tracks = []
    for b, s in enumerate(seqs):
        if s is None:
            continue
        t = s.num_frames
        est = [e[b] for e in estimates]
        inf = [jax.tree.map(lambda a, b=b: a[b], i) for i in infos]
        joints = _assemble(s.init, est, first)[:t]
        info = _assemble_info(
            inf,
            static["num_particles"],
            static["method"],
            static["root"],
            static["settings"],
            s,
            first,
        )
        info = {k: (v[:t] if isinstance(v, np.ndarray) else v) for k, v in info.items()}
        tracks.append(
            Track(
                joints,
                info,
                s.arm,
                static["method"],
                static["root"],
                static["num_particles"],
                seed,
                {**timing, "frames": t, "batch": len(real)},
            )
        )
    return tracks


def _assemble(init: np.ndarray, estimates: list[np.ndarray], first: int) -> np.ndarray:
    tracked = np.concatenate([init[None, first:]] + estimates, axis=0).astype(np.float64)
    if first:
        shoulder = np.broadcast_to(init[0], (tracked.shape[0], 1, 3))
        tracked = np.concatenate([shoulder, tracked], axis=1)
    return tracked


def _assemble_info(infos, particles, method, root, settings, seq, first) -> dict:
    k = num_tracked(root)
    cat = lambda name, fill: np.concatenate(  # noqa: E731
        [np.full((1, k), fill)] + [np.asarray(getattr(i, name)) for i in infos], axis=0
    )
    ess = cat("ess", float(particles if method == "hjm" else particles**k))
    best = cat("max_log_likelihood", 0.0)
    per_joint, whole = likelihood_weights(settings, root)
    weights = np.asarray(per_joint) if method == "hjm" else np.full(k, whole)
    return {
        "joints": list(joint_names(seq.arm)[first:]),
        "ess": ess,
        "log_evidence": cat("log_evidence", 0.0),
        "similarity": similarity_of(best, settings, seq.num_views, weights),
        "lost": cat("lost", False).astype(bool),
    }
