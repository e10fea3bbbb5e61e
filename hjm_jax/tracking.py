"""`track`: a sequence in, a Track out. Streams frames to the jitted filters in fixed chunks.

The frame loop is one `lax.scan` per chunk of `chunk_size` frames; the last chunk is padded
(and masked), so neither the video's length nor the chunking changes what is compiled or
what comes out. The key of frame t is `fold_in(key, t)`.
"""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import camera as camera_lib
from .arm import (
    Scene,
    likelihood_weights,
    make_arm_model,
    reference_histograms,
    root_scale_tril,
    similarity_of,
)
from .base import scan_frames
from .errors import InputError
from .hjm_filter import make_hjm_filter
from .io import write_joint_csv, write_json
from .joints import joint_names
from .naive_filter import make_naive_filter
from .sequence import Sequence
from .settings import Settings

METHODS = ("hjm", "naive")
ROOTS = ("tracked", "fixed")
MAX_NAIVE_PARTICLES = 10**6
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


def num_tracked(root: str) -> int:
    return 3 if root == "tracked" else 2


def check_options(particles: Any, method: str, root: str, seed: Any = 0) -> int:
    """Validate the tracking options; return the particle count."""
    if method not in METHODS:
        raise InputError(f"--method: must be one of {', '.join(METHODS)}, got {method!r}")
    if root not in ROOTS:
        raise InputError(f"--root: must be one of {', '.join(ROOTS)}, got {root!r}")
    if isinstance(particles, bool) or not isinstance(particles, (int, np.integer)):
        raise InputError(f"--particles: must be a whole number, got {particles!r}")
    if particles < 1:
        raise InputError(f"--particles: must be at least 1, got {particles}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**32:
        raise InputError(f"--seed: must be a whole number from 0 to 2^32-1, got {seed!r}")
    k = num_tracked(root)
    if method == "naive" and particles**k > MAX_NAIVE_PARTICLES:
        hint = " (try --root fixed)" if root == "tracked" else ""
        raise InputError(
            f"--particles: the naive filter would need N^K = {particles}^{k} = {particles**k:,} "
            f"whole-arm particles, over {MAX_NAIVE_PARTICLES:,}{hint}"
        )
    return int(particles)


def memory_needed(particles: int, method: str, root: str, settings: Settings, views: int) -> int:
    """Rough peak bytes of one filter step: per scored particle, its samples and histogram."""
    k = num_tracked(root)
    samples = max(settings.samples_along * settings.samples_across, settings.patch_samples**2)
    per_particle = views * (samples * 4 * 3 * 4 * 3 + settings.num_bins * 4 * 3)
    if method == "naive":
        scored = min(particles**k, settings.block_size)
        carried = particles**k * k * 3 * 4 * 8
    else:
        scored = particles
        carried = particles * k * 3 * 4 * 8
    return scored * per_particle + carried


def _physical_memory() -> int:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 8 << 30


def check_memory(particles: int, method: str, root: str, settings: Settings, views: int) -> None:
    need = memory_needed(particles, method, root, settings, views)
    have = _physical_memory()
    if need > have // 2:
        raise InputError(
            f"--particles: {particles} particles would need about {need / 2**30:.1f} GiB, "
            f"more than half of this machine's {have / 2**30:.1f} GiB"
        )


def _make_filter(scene: Scene, settings: Settings, method: str, root: str, num_particles: int):
    model = make_arm_model(scene, settings, root=root)
    make = make_hjm_filter if method == "hjm" else make_naive_filter
    n = num_particles if method == "hjm" else num_particles ** len(model.parents)
    return make(
        model,
        num_particles=n,
        resampler=settings.resampler,
        resample_threshold=settings.resample_threshold,
    )


_STATIC = ("settings", "method", "root", "num_particles")


@functools.partial(jax.jit, static_argnames=_STATIC)
def _start(frame0, cameras, pose, *, settings, method, root, num_particles):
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


@functools.partial(jax.jit, static_argnames=_STATIC, donate_argnames=("state",))
def _run_chunk(
    key, state, frames, frame_indices, valid, scene, *, settings, method, root, num_particles
):
    """Filter one chunk of frames (C, V, H, W, 3) in one scan."""
    filt = _make_filter(scene, settings, method, root, num_particles)
    return scan_frames(filt.step, key, state, frames, frame_indices, valid)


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
    settings = (settings or Settings()).validate()
    particles = check_options(particles, method, root, seed)
    if not isinstance(chunk_size, int) or chunk_size < 1:
        raise InputError(f"chunk_size: must be a positive whole number, got {chunk_size!r}")
    check_memory(particles, method, root, settings, seq.num_views)
    static = dict(settings=settings, method=method, root=root, num_particles=particles)
    cameras = camera_lib.stack(seq.cameras)
    key = jax.random.PRNGKey(seed)
    first = 0 if root == "tracked" else 1
    estimates, infos = [], []
    timing = {"decode_s": 0.0, "filter_s": 0.0, "compile_s": 0.0}
    done = 0
    t_decode = time.perf_counter()
    chunks = seq.packed_chunks(chunk_size)
    _, frame0 = next(chunks)
    timing["decode_s"] += time.perf_counter() - t_decode
    t0 = time.perf_counter()
    # device_put of an aligned host array is zero-copy on a CPU; each chunk is a fresh
    # buffer, so nothing overwrites frames a dispatched computation may still read.
    scene, state = _start(
        jax.device_put(frame0)[0], cameras, jnp.asarray(seq.init, jnp.float32), **static
    )
    jax.block_until_ready(state)
    timing["filter_s"] += time.perf_counter() - t0
    done = 1
    if progress:
        progress(1)
    # Dispatch is asynchronous: the next chunk is decoded while the current one computes,
    # and a chunk's results are fetched only after the next has been dispatched.
    pending = None

    def collect(pending):
        n, est, info = pending
        est, info = jax.device_get((est, info))
        estimates.append(est[:n])
        infos.append(jax.tree.map(lambda a: a[:n], info))
        if progress:
            progress(n)

    t_decode = time.perf_counter()
    for n, frames in chunks:
        timing["decode_s"] += time.perf_counter() - t_decode
        t0 = time.perf_counter()
        ts = np.arange(done, done + chunk_size, dtype=np.int32)
        valid = np.arange(chunk_size) < n
        state, (est, info) = _run_chunk(
            key, state, jax.device_put(frames), ts, valid, scene, **static
        )
        if pending is not None:
            collect(pending)
        pending = (n, est, info)
        timing["filter_s"] += time.perf_counter() - t0
        done += n
        t_decode = time.perf_counter()
    if pending is not None:
        t0 = time.perf_counter()
        collect(pending)
        timing["filter_s"] += time.perf_counter() - t0
    joints = _assemble(seq.init, estimates, first)
    info = _assemble_info(infos, particles, method, root, settings, seq, first)
    timing["frames"] = seq.num_frames
    return Track(joints, info, seq.arm, method, root, particles, seed, timing)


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
