"""The jitted programs: start a sequence, run a chunk of frames, and their sharded forms.

Pure functions of arrays: no files, no OpenCV, no host threads. `Static` holds what shapes the
program (settings without their traced fields, method, chain, particles); everything that
differs between sequences of the same shapes — frames, cameras, the initial pose, view
weights, the traced settings — is an argument, so such sequences share one compiled program.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray, UInt32

from hjm_jax.arm.model import ArmModel, Scene, make_scene
from hjm_jax.data.calibration import Camera
from hjm_jax.filters.base import Filter, FilterState, StepInfo, scan_frames
from hjm_jax.filters.hjm import make_hjm_filter
from hjm_jax.filters.naive import make_naive_filter
from hjm_jax.joints import Chain
from hjm_jax.settings import Settings


class Static(NamedTuple):
    """The compiled program's static key (hashable)."""

    settings: Settings  # `Settings.static()`: traced fields at their defaults
    method: str
    chain: Chain
    num_particles: int  # N per joint (the naive filter uses N^K whole-arm particles)


def make_filter(scene: Scene, static: Static) -> Filter:
    """The HJM or the naive filter over the arm model of `scene`."""
    model = ArmModel(scene, static.settings, static.chain)
    s = static.settings
    if static.method == "hjm":
        make, n = make_hjm_filter, static.num_particles
    else:
        make, n = make_naive_filter, static.num_particles ** len(static.chain.tracked)
    return make(
        model,
        num_particles=n,
        resampler=s.resampler,
        resample_threshold=s.resample_threshold,
        recovery=s.recovery,
    )


def start(
    frame0: UInt32[Array, "views height width"],
    cameras: Camera,
    pose: Float[Array, "3 3"],
    view_weights: Float[Array, " views"],
    traced: dict[str, Array],
    *,
    static: Static,
) -> tuple[Scene, FilterState]:
    """The scene (references from frame 0 and the given pose) and the initial state."""
    pose = pose.astype(jnp.float32)
    scene = make_scene(static.settings, static.chain, frame0, cameras, pose, view_weights, traced)
    tracked = pose[np.asarray(static.chain.tracked)]
    state = make_filter(scene, static).init(jax.random.PRNGKey(0), tracked)
    return scene, state


def run_chunk(
    key: PRNGKeyArray,
    state: FilterState,
    frames: UInt32[Array, "chunk views height width"],
    frame_indices: Int[Array, " chunk"],
    valid: Bool[Array, " chunk"],
    scene: Scene,
    *,
    static: Static,
) -> tuple[FilterState, tuple[Float[Array, "chunk joints 3"], StepInfo]]:
    """Filter one chunk of packed frames in one scan (padded frames masked by `valid`)."""
    return scan_frames(make_filter(scene, static).step, key, state, frames, frame_indices, valid)


start_jit = jax.jit(start, static_argnames="static")
run_chunk_jit = jax.jit(run_chunk, static_argnames="static", donate_argnames="state")


def mesh():
    """All local devices along one "batch" axis."""
    from jax.sharding import Mesh

    return Mesh(np.array(jax.local_devices()), ("batch",))


# Over several devices, each device runs the single-sequence program on its own sequence
# (`shard_map`), rather than one `vmap`ped program over the batch: a vmapped program
# reduces over particles in another order, and a particle filter amplifies last-bit
# differences into different random paths (measured: tracks 10-60 mm apart at batch 8).
@functools.partial(jax.jit, static_argnames="static", donate_argnames="state")
def run_chunk_sharded(key, state, frames, frame_indices, valid, scene, *, static: Static):
    """`run_chunk` over a leading batch axis of sequences, one per local device."""
    from jax.sharding import PartitionSpec

    def per_device(*args):
        one = jax.tree.map(lambda a: a[0], args)
        return jax.tree.map(lambda a: a[None], run_chunk(*one, static=static))

    spec = PartitionSpec("batch")
    return jax.shard_map(per_device, mesh=mesh(), in_specs=spec, out_specs=spec)(
        key, state, frames, frame_indices, valid, scene
    )
