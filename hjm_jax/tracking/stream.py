"""The host side of tracking: frames read into reused buffers, placed on the devices, fed to
the jitted programs chunk by chunk, results collected into Tracks; several such streams at
once on host threads.

The frame loop is one `lax.scan` per chunk of `chunk_size` frames; the last chunk is padded
(and masked), so neither the video's length nor the chunking changes what is compiled or
what comes out. The key of frame t is `fold_in(key, t)`.
"""

from __future__ import annotations

import itertools
import os
import threading
import time
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, wait

import jax
import numpy as np

from hjm_jax.arm import projection
from hjm_jax.arm.scene import needs_plates
from hjm_jax.data import opencv, plates
from hjm_jax.data.sequence import Sequence, aligned_empty
from hjm_jax.data.track import Track
from hjm_jax.errors import HJMWarning, InputError
from hjm_jax.filters import smoother
from hjm_jax.filters.base import shape_of
from hjm_jax.joints import sides, torso_names
from hjm_jax.tracking import programs
from hjm_jax.tracking.options import RunOptions, smooth_bound


class Stopped(Exception):
    """A stream stopped early because another one failed or was interrupted."""


# Programs compile on these host threads while the host goes on (XLA releases the GIL).
_compiler = ThreadPoolExecutor(2, thread_name_prefix="hjm-compile")


class _OneDevice:
    """One sequence through the single-sequence programs; its results come as a list of one
    device's, as `_Sharded`'s do, and gain their batch axis of 1 in `collect`.

    The first call's compilation is pipelined: the start program is traced, then compiled on
    a host thread while the chunk program is traced from the start's output shapes and
    compiled on another, so the start's compilation, its run and the first chunk's decoding
    happen during the chunk program's. The programs' own calls then find them compiled;
    nothing about the results changes. On two cores this gains nothing measurable (XLA's
    compilation keeps 1.6 of them busy, and the tracing beside it slows as much); with more,
    the start's compilation is off the first call's path
    (docs/records/2026-12-20-first-call-pipelined.md)."""

    def __init__(self):
        self.chunk_compiled = None

    def start(self, frame0, cameras, poses, weights, traced, plates, torsos, key, static, ahead):
        args = (
            jax.device_put(frame0[0, 0]),
            cameras[0],
            poses[0],
            weights[0],
            traced,
            plates[0],
            torsos[0],
        )
        if ahead is not None:  # the shapes of a chunk's (frames, keypoints, ts, valid)
            start = programs.start_jit.trace(*args, static=static)
            start_compiled = _compiler.submit(start.lower().compile)
            scene, state = jax.tree.map(shape_of, start.out_info)
            chunk = programs.run_chunk_jit.trace(key, state, *ahead, scene, static=static)
            self.chunk_compiled = _compiler.submit(chunk.lower().compile)
            start_compiled.result()
        scene, state = programs.start_jit(*args, static=static)
        return scene, state, key

    def run(self, key, state, frames, keypoints, ts, valid, scene, static):
        if self.chunk_compiled is not None:
            self.chunk_compiled.result()
            self.chunk_compiled = None
        kp = None if keypoints is None else keypoints[0]
        state, out = programs.run_chunk_jit(
            key, state, jax.device_put(frames[0]), kp, ts[0], valid[0], scene, static=static
        )
        return state, [out]


class _Sharded:
    """One sequence per local device, each through the single-sequence programs placed on
    its device (dispatched asynchronously, so the devices run together). The same compiled
    program on every device gives every sequence the numbers it gets alone, bit for bit:
    one program over a device mesh fuses and rounds differently, and a particle filter
    amplifies last-bit differences into different random paths."""

    def __init__(self):
        self.devices = jax.local_devices()

    def start(self, frame0, cameras, poses, weights, traced, plates, torsos, key, static, ahead):
        del ahead  # each device compiles its programs at their first call
        scenes, states = [], []
        for b, device in enumerate(self.devices[: len(cameras)]):
            put = lambda x, device=device: jax.device_put(x, device)  # noqa: E731
            scene, state = programs.start_jit(
                put(frame0[b, 0]),
                put(cameras[b]),
                put(poses[b]),
                put(weights[b]),
                put(traced),
                put(plates[b]),
                put(torsos[b]),
                static=static,
            )
            scenes.append(scene)
            states.append(state)
        keys = [jax.device_put(key, d) for d in self.devices[: len(cameras)]]
        return scenes, states, keys

    def run(self, keys, states, frames, keypoints, ts, valid, scenes, static):
        new_states, outs = [], []
        for b, device in enumerate(self.devices[: len(states)]):
            put = lambda x, device=device: jax.device_put(x, device)  # noqa: E731
            state, out = programs.run_chunk_jit(
                keys[b],
                states[b],
                put(frames[b]),
                None if keypoints is None else put(keypoints[b]),
                put(ts[b]),
                put(valid[b]),
                scenes[b],
                static=static,
            )
            new_states.append(state)
            outs.append(out)
        return new_states, outs


def drive(
    seqs: list[Sequence | None],
    options: RunOptions,
    progress: Callable[[int], None] | None = None,
    *,
    sharded: bool = False,
    stop: threading.Event | None = None,
    streams: int = 1,
) -> list[Track]:
    """Track sequences (None = an empty padding entry) chunk by chunk.

    Unsharded, `seqs` holds one sequence and the single-sequence programs run; sharded,
    every array gains a leading batch axis, one sequence per local device. `streams`: how
    many such calls run at once (they share the host memory of the backward pass).
    """
    if options.settings.likelihood.keypoint_untangle_time:
        seqs = [s if s is None else s.untangled_in_time() for s in seqs]
    real = [s for s in seqs if s is not None]
    lead = real[0]
    num, views, (height, width) = len(seqs), lead.num_views, lead.padded_shape
    chunk = options.chunk_size
    # Keypoints are evidence where the sequences have them (a batch groups alike ones).
    with_keypoints = any(s.has_keypoints for s in real)
    with_torso = tracks_torso(lead, options)
    smooth = backward_pass(real, options, streams * len(seqs))
    static = programs.Static(
        options.settings.static(),
        options.method,
        options.chain,
        options.particles,
        with_keypoints,
        len(sides(lead.arm)),
        smooth,
        with_torso,
    )
    traced = options.settings.traced()
    devices = _Sharded() if sharded else _OneDevice()
    readers = [s.reader() if s is not None else None for s in seqs]
    timing = {"decode_s": 0.0, "filter_s": 0.0}

    # Chunk buffers are reused in turn: fresh ones cost a page fault per 4 KiB (measured
    # 0.36 ms a 640x480 frame, more than converting it). A buffer is refilled only after
    # the chunk that read it has been collected, two chunks later.
    ring = itertools.cycle(
        [aligned_empty((num, chunk, views, height, width), np.uint32) for _ in range(2)]
    )

    def read(buf):
        """(counts per entry, `buf` (num, n, V, H, W)) filled with the next n frames."""
        t0 = time.perf_counter()
        counts = []
        with opencv.single_threaded():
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
    filled = [s or lead for s in seqs]
    cameras = [projection.stack(s.cameras) for s in filled]
    poses = [projection.on_device(s.init) for s in filled]
    weights = [projection.on_device(s.view_weights) for s in filled]
    t0 = time.perf_counter()
    # One pass over each real sequence's frames; padding entries share the lead's plates.
    own = [background_plates(s, options) if s is not None else None for s in seqs]
    lead_plates = next(p for p, s in zip(own, seqs, strict=True) if s is not None)
    plates = [p if s is not None else lead_plates for p, s in zip(own, seqs, strict=True)]
    timing["plates_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    torsos = [None] * num  # the torso's points at frame 0, on the device where it is tracked
    if with_torso:
        torsos = [tuple(map(projection.on_device, s.torso_points())) for s in filled]
    lengths = np.array([s.num_frames if s is not None else 0 for s in seqs])
    ahead = None  # what a chunk's inputs look like, for the chunk program to compile early
    if lengths.max() > 1:
        ahead = (
            jax.ShapeDtypeStruct((chunk, views, height, width), np.uint32),
            jax.ShapeDtypeStruct((chunk, *lead.keypoint_chunk(0, 1).shape[1:]), np.float32)
            if with_keypoints
            else None,
            jax.ShapeDtypeStruct((chunk,), np.int32),
            jax.ShapeDtypeStruct((chunk,), np.bool_),
        )
    scene, state, keys = devices.start(
        frame0,
        cameras,
        poses,
        weights,
        traced,
        plates,
        torsos,
        programs.sequence_key(options.seed),
        static,
        ahead,
    )
    jax.block_until_ready(state)
    timing["filter_s"] += time.perf_counter() - t0
    if progress:
        progress(len(real))
    estimates, infos = [], []
    backward = None  # the backward pass's programs, compiling beside the forward pass

    def collect(pending):
        nonlocal backward
        n, out = pending
        got = jax.device_get(out)
        if isinstance(got, list):  # one result per device: stack the batch axis
            got = jax.tree.map(lambda *a: np.stack(a), *got)
        est, info = got
        estimates.append(est)
        infos.append(info)
        if smooth and backward is None:  # one frame of one arm of (entries, chunk, ...)
            frame = jax.tree.map(
                lambda a: jax.ShapeDtypeStruct(_one_arm(a.shape, static, 2), a.dtype),
                info.cloud,
            )
            backward = _compiler.submit(
                smoother.compile_ahead,
                frame,
                parents=options.chain.parents,
                point=programs.point_estimator(static.settings),
                chunk=options.chunk_size,
                last_options=programs.once_options(),
            )
        if progress:
            progress(n)

    # Dispatch is asynchronous: the next chunk is decoded while this one computes, and a
    # chunk's results are fetched only once the next one has been dispatched.
    pending, done = None, 1
    while done < lengths.max():
        if stop is not None and stop.is_set():
            raise Stopped
        counts, frames = read(next(ring))
        t0 = time.perf_counter()
        ts = np.ascontiguousarray(
            np.broadcast_to(np.arange(done, done + chunk, dtype=np.int32), (num, chunk))
        )
        valid = np.arange(chunk)[None, :] < counts[:, None]
        keypoints = None
        if with_keypoints:
            keypoints = np.stack(
                [(s or lead).keypoint_chunk(done, chunk) for s in seqs]
            )  # padding entries' frames are masked out, whatever their keypoints
        state, out = devices.run(keys, state, frames, keypoints, ts, valid, scene, static)
        if pending is not None:
            collect(pending)
        pending = (int(counts.sum()), out)
        timing["filter_s"] += time.perf_counter() - t0
        done += chunk
    if pending is not None:
        t0 = time.perf_counter()
        collect(pending)
        timing["filter_s"] += time.perf_counter() - t0
    smoothed = {}
    if smooth:
        t0 = time.perf_counter()
        if backward is not None:
            backward.result()
        scenes = scene if isinstance(scene, list) else [scene]
        for b, s in enumerate(seqs):
            if s is not None:
                smoothed[b] = _smooth(s, b, estimates, infos, scenes[b], static, options)
        timing["smooth_s"] = time.perf_counter() - t0
    return [
        _track(
            s,
            b,
            estimates,
            infos,
            options,
            {**timing, "frames": s.num_frames, "batch": len(real)},
            smoothed.get(b),
        )
        for b, s in enumerate(seqs)
        if s is not None
    ]


def backward_pass(seqs: list[Sequence], options: RunOptions, at_once: int = 1) -> bool:
    """Whether these sequences (run as one program, alike in arms and keypoints; `at_once`
    sequences tracked at the same time in all) get the backward pass
    (`RunOptions.smooths`); where only their length keeps it from running by default, a
    warning says so."""
    frames = max(s.num_frames for s in seqs)
    on = options.smooths(seqs[0], frames, at_once)
    if not on and options.smooth is None and options.smooths(seqs[0], 0):
        size = options.smooth_bytes(seqs[0], frames) / 2**30
        warnings.warn(
            f"{seqs[0].name}: {frames} frames: the backward pass would keep {size:.1f} GiB "
            f"on the host, over {smooth_bound(at_once) / 2**30:.1f} GiB; tracked forward "
            "only (--smooth runs it anyway)",
            HJMWarning,
            stacklevel=2,
        )
    return on


def tracks_torso(seq: Sequence, options: RunOptions) -> bool:
    """Whether the torso is tracked (`RunOptions.tracks_torso`); the backward pass, asked
    for, is refused with it."""
    on = options.tracks_torso(seq)
    if on and options.smooth:  # asked for; by default it is left out with a torso
        raise InputError(
            f"{seq.name}: the backward pass (smooth) does not yet run with a tracked torso "
            '(settings torso.use = "off" keeps free shoulders)'
        )
    return on


def background_plates(seq: Sequence, options: RunOptions):
    """(packed plates (V, H, W), which views have one) where the term table has "plate"
    terms (`hjm_jax.data.plates`: one more pass over the frames), else None. A view whose
    camera moved has none, and a warning says so; the track goes on without it."""
    if not needs_plates(options.settings, options.chain, seq.num_views):
        return None
    found = plates.background_plates(seq)
    for v, reason in enumerate(found.reasons):
        if reason:
            warnings.warn(f"view {v}: no background plate: {reason}", HJMWarning, stacklevel=2)
    return plates.pack(found.images), found.ok


def _one_arm(shape: tuple[int, ...], static: programs.Static, lead: int) -> tuple[int, ...]:
    """A cloud array's shape for one arm of one frame: what follows its `lead` leading axes
    and, with two arms, the arms axis after them."""
    return shape[lead + (static.arms > 1) :]


def _smooth(seq, b, estimates, infos, scene, static, options: RunOptions):
    """Entry b's backward pass over the forward pass's particles (frames 1 on): smoothed
    estimates (T - 1, arms, K, 3) and effective sample sizes (T - 1, arms, K)."""
    n = seq.num_frames - 1
    est = np.concatenate([e[b] for e in estimates])[:n].reshape(n, static.arms, -1, 3)
    clouds = jax.tree.map(
        lambda *a: np.concatenate([x[b] for x in a])[:n], *[i.cloud for i in infos]
    )
    clouds = jax.tree.map(
        lambda a: a.reshape(n, static.arms, *_one_arm(a.shape, static, 1)), clouds
    )
    centres, radii = jax.device_get(programs.anchors_jit(scene, static=static))
    centres = np.reshape(centres, (static.arms, -1, 3))
    radii = np.reshape(radii, (static.arms, -1))
    point = programs.point_estimator(static.settings)
    out = [
        smoother.smooth_track(
            jax.tree.map(lambda a, arm=arm: a[:, arm], clouds),
            est[:, arm],
            parents=options.chain.parents,
            centres=centres[arm],
            radii=radii[arm],
            point=point,
            chunk=options.chunk_size,
            last_options=programs.once_options(),
        )
        for arm in range(static.arms)
    ]
    return np.stack([o[0] for o in out], 1), np.stack([o[1] for o in out], 1)


def _track(seq, b, estimates, infos, options: RunOptions, timing, smoothed=None) -> Track:
    """Entry b's Track: the chunks' estimates after the given pose (the backward pass's
    where `smoothed` holds them), the info beside them (with both arms, each arm's tracked
    joints in turn)."""
    t, k = seq.num_frames, len(options.chain.tracked)
    arms = len(sides(seq.arm))
    given = np.asarray(seq.init)[options.chain.rows(arms)]
    if smoothed is not None:
        later = [smoothed[0].reshape(t - 1, arms * k, 3)]
    else:
        later = [e[b].reshape(len(e[b]), arms * k, 3) for e in estimates]
    tracked = np.concatenate([given[None], *later]).astype(np.float64)
    joints = options.chain.full_pose(tracked, seq.init)[:t]
    particles = options.particles if options.method == "hjm" else options.particles**k

    def per_frame(name, frame0):
        rows = [np.full((1, arms * k), frame0)] + [
            np.asarray(getattr(i, name))[b].reshape(-1, arms * k) for i in infos
        ]
        return np.concatenate(rows, axis=0)[:t]

    info = {
        "joints": options.chain.names(seq.arm),
        "ess": per_frame("ess", float(particles)),
        "log_evidence": per_frame("log_evidence", 0.0),
        "similarity": per_frame("similarity", 1.0),
        "lost": per_frame("lost", False).astype(bool),
        "refined": per_frame("refined", 0.0),
    }
    if infos and infos[0].torso is not None:  # the torso's points the init gave, per frame
        points, known = seq.torso_points()
        later = [np.asarray(i.torso)[b] for i in infos]
        info["torso_points"] = [n for n, kn in zip(torso_names(seq.arm), known, strict=True) if kn]
        info["torso"] = np.concatenate([points[None], *later])[:t][:, known].astype(np.float64)
    if smoothed is not None:
        first = np.full((1, arms * k), float(particles))
        info["smoothed_ess"] = np.concatenate([first, smoothed[1].reshape(t - 1, arms * k)])
    return Track(
        joints,
        info,
        seq.arm,
        options.method,
        options.root,
        options.particles,
        options.seed,
        timing,
    )


def usable_cores() -> int:
    """The CPU cores this process may run on (its affinity where the OS has one)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def run_streams(
    seqs: list[Sequence],
    options: RunOptions,
    batch_size: int,
    progress: Callable[[int], None] | None = None,
) -> list[Track]:
    """Track many sequences, `batch_size` at once over all local devices.

    Sequences with the same number of views, padded frame size, arms, with or without
    keypoints and a tracked torso, are grouped; a group is
    cut into programs of one sequence per local device (padded with masked empty entries),
    and `batch_size` / devices such programs (at most two per CPU core) run at once, each
    driven from its own host thread. A failing stream stops the others at their next chunk
    and its own error is raised.
    """
    width = jax.local_device_count()  # sequences per program: one per device
    groups: dict[tuple, list[int]] = {}
    for i, s in enumerate(seqs):
        torso = tracks_torso(s, options)
        key = (s.num_views, s.padded_shape, s.has_keypoints, len(sides(s.arm)), torso)
        groups.setdefault(key, []).append(i)
    jobs = [m[i : i + width] for m in groups.values() for i in range(0, len(m), width)]
    lock, stop = threading.Lock(), threading.Event()

    def report(n: int) -> None:
        with lock:
            progress(n)

    def run(part: list[int]) -> list[Track]:
        batch = [seqs[i] for i in part] + [None] * (width - len(part))
        try:
            if stop.is_set():
                raise Stopped
            return drive(
                batch,
                options,
                progress and report,
                sharded=width > 1,
                stop=stop,
                streams=streams,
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
        except Stopped:
            wait(futures)  # raise the error that stopped the others
            errors = [e for e in map(_error, futures) if e and not isinstance(e, Stopped)]
            raise errors[0] from None
        except BaseException:  # Ctrl-C included: stop the streams before leaving
            stop.set()
            raise
    return out


def _error(future) -> BaseException | None:
    return None if future.cancelled() else future.exception()
