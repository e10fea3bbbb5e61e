"""Checks of the tracking options, and what they would cost, without JAX (the command line
answers bad input before JAX is imported)."""

from __future__ import annotations

import os
from typing import Any, NamedTuple

import numpy as np

from hjm_jax.errors import InputError
from hjm_jax.joints import JOINTS, ROOTS, Chain, chain, sides
from hjm_jax.settings import KEYPOINT_REGIONS, Settings

METHODS = ("hjm", "naive")
DEFAULT_CHUNK = 64
MAX_NAIVE_PARTICLES = 10**6


def check_positive_whole(name: str, value: Any) -> int:
    """`value` if it is a whole number of at least 1, else InputError naming `name`."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise InputError(f"{name}: must be a positive whole number, got {value!r}")
    return int(value)


def check_smooth(smooth: bool | None, method: str) -> None:
    """The backward pass runs over the HJM filter's particles only (None: where it pays)."""
    if smooth and method != "hjm":
        raise InputError(
            "--smooth: the backward pass runs over the HJM filter's particles "
            f"(--method hjm), not the {method} filter's"
        )


def num_tracked(root: str) -> int:
    return len(chain(root).tracked)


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
    r = settings.regions
    samples = max(r.samples_along * r.samples_across, r.patch_samples**2)
    per_particle = views * (samples * 4 * 3 * 4 * 3 + settings.histogram.num_cells * 4 * 3)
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


# The backward pass keeps every frame's particles on the host; by default it runs only while
# they take at most this much, and a quarter of the machine's memory, shared by the
# sequences tracked at once (a longer recording is tracked forward only, with a warning).
SMOOTH_BY_DEFAULT_BYTES = 2 << 30


def smooth_bound(streams: int = 1) -> int:
    """Host bytes one of `streams` sequences tracked at once may keep for the backward pass
    it gets by default."""
    return min(SMOOTH_BY_DEFAULT_BYTES, _physical_memory() // 4) // max(streams, 1)


class RunOptions(NamedTuple):
    """Validated tracking options: what `track` and `track_batch` run with."""

    particles: int
    method: str
    chain: Chain
    seed: int
    settings: Settings
    chunk_size: int
    # The backward pass after the forward one (the HJM filter's): True, False, or None for
    # where it was measured to pay, sequences with keypoints (`smooths`).
    smooth: bool | None = None

    @property
    def root(self) -> str:
        return self.chain.root

    def tracks_torso(self, seq) -> bool:
        """Whether the torso is tracked for `seq` (`Torso.use` "auto", the HJM filter with a
        tracked shoulder, and init.json holding a torso point beside the arm)."""
        return (
            self.settings.torso.use == "auto"
            and self.method == "hjm"
            and self.chain.root_tracked
            and seq.has_torso
        )

    def smooth_bytes(self, seq, frames: int | None = None) -> int:
        """Host bytes the backward pass keeps for `seq` (or `frames` of it): per tracked joint
        of every arm and frame, N (D + 1) float32 and the prior beside them."""
        joints = len(self.chain.tracked) * len(sides(seq.arm))
        frames = seq.num_frames if frames is None else frames
        return joints * (self.particles * 4 + 3 + 2 * 9 + 2 + 1) * 4 * frames

    def smooths(self, seq, frames: int | None = None, streams: int = 1) -> bool:
        """Whether `seq` (of `frames` frames, one of `streams` sequences tracked at once)
        gets the backward pass: as asked, or by default where it has keypoints (the HJM
        filter, no tracked torso, and the particles within `smooth_bound(streams)`;
        docs/records/2026-12-20-the-whole-recording.md)."""
        if self.smooth is not None:
            return self.smooth
        return (
            seq.has_keypoints
            and self.method == "hjm"
            and not self.tracks_torso(seq)
            and self.smooth_bytes(seq, frames) <= smooth_bound(streams)
        )


def resolve(
    particles: Any = 200,
    method: str = "hjm",
    root: str = "tracked",
    seed: Any = 0,
    settings: Settings | None = None,
    chunk_size: Any = DEFAULT_CHUNK,
    *,
    views: int = 1,
    at_once: int = 1,
    smooth: bool | None = None,
) -> RunOptions:
    """Validate every tracking option once, at the API's edge (no JAX needed); the memory
    of `at_once` sequences of `views` views in flight is checked too."""
    settings = (settings if settings is not None else Settings()).validate()
    particles = check_options(particles, method, root, seed)
    check_positive_whole("chunk_size", chunk_size)
    check_memory(particles * at_once, method, root, settings, views)
    tracked = chain(root)
    # Keypoint terms score only where a sequence has keypoints: every tracked joint needs
    # another.
    scored = {
        j for t in settings.likelihood.terms for j in t.factors if t.region not in KEYPOINT_REGIONS
    }
    for arm_joint in tracked.tracked:
        if arm_joint not in scored:
            raise InputError(
                f"settings.likelihood.terms: no term scores the {JOINTS[arm_joint]} "
                f"(tracked with --root {root})"
            )
    check_smooth(smooth, method)
    return RunOptions(
        particles,
        method,
        tracked,
        int(seed),
        settings,
        int(chunk_size),
        None if smooth is None else bool(smooth),
    )
