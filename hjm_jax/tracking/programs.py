"""The jitted programs: start a sequence and run a chunk of frames (on any one device).

Pure functions of arrays: no files, no OpenCV, no host threads. `Static` holds what shapes the
program (settings without their traced fields, method, chain, particles); everything that
differs between sequences of the same shapes — frames, cameras, the initial pose, view
weights, the traced settings — is an argument, so such sequences share one compiled program.
"""

from __future__ import annotations

import functools
import threading
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray, UInt32

from hjm_jax.arm.model import ArmModel, Observation
from hjm_jax.arm.scene import Scene, make_scene
from hjm_jax.body.torso import TorsoModel, make_torso_scene, place, torso_frame
from hjm_jax.data.calibration import Camera
from hjm_jax.filters.base import (
    Filter,
    FilterState,
    JointContext,
    StepInfo,
    scan_frames,
    weighted_mean,
    weighted_mode,
)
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
    keypoints: bool = False  # the sequence has keypoints, used as evidence
    arms: int = 1  # 1, or 2 for both arms (`arm="both"`: the right arm, then the left)
    smooth: bool = False  # keep each frame's particles for the backward pass
    torso: bool = False  # the torso is tracked, the root of the arms' shoulders


class Body(NamedTuple):
    """With a tracked torso, the carried state (or the scene) of the torso and the arms'."""

    torso: Any
    arms: Any

    @property
    def estimates(self):
        """The arms' estimates (what a chunk reports per frame)."""
        return self.arms.estimates


def _resampling(s: Settings) -> dict[str, Any]:
    """Every filter's resampling and recovery keywords (the arms' and the torso's)."""
    return dict(
        resampler=s.resampling.method,
        resample_threshold=s.resampling.threshold,
        recovery=s.recovery,
    )


def make_filter(scene: Scene, static: Static) -> Filter:
    """The HJM or the naive filter over the arm model of `scene`."""
    model = ArmModel(scene, static.settings, static.chain, static.keypoints)
    s = static.settings
    common = _resampling(s)
    if static.method == "hjm":
        return make_hjm_filter(
            model,
            num_particles=static.num_particles,
            layers=s.search.layers,
            layer_shrink=s.search.layer_shrink,
            layer_ess=s.search.layer_ess,
            keep_clouds=static.smooth,
            **common,
        )
    n = static.num_particles ** len(static.chain.tracked)
    return make_naive_filter(model, num_particles=n, **common)


def start(
    frame0: UInt32[Array, "views height width"],
    cameras: Camera,
    pose: Float[Array, "joints 3"],
    view_weights: Float[Array, " views"],
    traced: dict[str, Array],
    plates: tuple[UInt32[Array, "views height width"], Bool[Array, " views"]] | None = None,
    torso: tuple[Float[Array, "4 3"], Bool[Array, " 4"]] | None = None,
    *,
    static: Static,
) -> tuple[Scene, FilterState]:
    """The scene (references from frame 0 and the given pose, the background plates where
    the table has "plate" terms) and the initial state; with two arms (pose (6, 3)) each
    arm's, stacked on a leading axis; with a tracked torso (`torso`: its points at frame 0
    and which are known), `Body`s of the torso's and the arms'."""

    def one(arm_pose):
        scene = make_scene(
            static.settings,
            static.chain,
            frame0,
            cameras,
            arm_pose,
            view_weights,
            traced,
            static.keypoints,
            plates,
        )
        tracked = arm_pose[np.asarray(static.chain.tracked)]
        return scene, make_filter(scene, static).init(jax.random.PRNGKey(0), tracked)

    pose = pose.astype(jnp.float32)
    if static.arms == 1:
        scene, state = one(pose)
    else:
        scene, state = lax.map(one, pose.reshape(static.arms, 3, 3))
    if not static.torso:
        return scene, state
    points, known = torso
    known = known.astype(bool)
    c0, local = torso_frame(points.astype(jnp.float32), known)
    s = static.settings
    torso_scene = make_torso_scene(s.torso, s.histogram, frame0, cameras, local, known, c0)
    body_scene = Body(torso_scene, scene)
    torso_state = torso_filter(body_scene, state, static).init(
        jax.random.PRNGKey(0), torso_scene.start[None]
    )
    return body_scene, Body(torso_state, state)


def torso_filter(scenes: Body, arm_states, static: Static, obs=None) -> Filter:
    """The HJM filter over the torso alone (`torso_model`)."""
    return make_hjm_filter(
        torso_model(scenes, arm_states, static, obs),
        num_particles=static.num_particles,
        **_resampling(static.settings),
    )


def torso_model(scenes: Body, arm_states, static: Static, obs=None) -> TorsoModel:
    """The torso's `TorsoModel`, scored by the body rectangle and each arm's shoulder factor
    at the shoulder a torso particle carries (the arms' states of the previous frame: their
    elbows and wrists carried with it, as for a shoulder)."""
    s, arm_scenes = static.settings, scenes.arms

    def shoulder_scores(anchors):
        def one(inputs):
            arm, scene, state, at = inputs
            model = ArmModel(scene, s, static.chain, static.keypoints)
            ctx = JointContext(
                0, state.estimates, None, None, state.model_state, arm_observation(obs, arm), True
            )
            return model.score(ctx, at).log_likelihood

        if static.arms == 1:
            return one((0, arm_scenes, arm_states, anchors[0]))
        return jnp.sum(lax.map(one, (jnp.arange(static.arms), arm_scenes, arm_states, anchors)), 0)

    one_scene = arm_scenes if static.arms == 1 else jax.tree.map(lambda a: a[0], arm_scenes)
    return TorsoModel(
        scenes.torso,
        s.torso,
        s.histogram,
        one_scene.cameras,
        one_scene.view_weights,
        one_scene.likelihood_scale,
        shoulder_scores,
        tuple(range(static.arms)),
    )


def arm_observation(obs: Observation | None, arm, anchor=None) -> Observation | None:
    """What arm `arm` sees of a frame: its own detections first (the keypoint array's two
    arms swapped for arm 1), and its shoulder's place on the torso."""
    if obs is None:
        return None
    kp = obs.keypoints
    if kp is not None:  # (views, people, 2 arms, 3, 3): this arm first
        kp = jnp.where(jnp.asarray(arm) == 0, kp, jnp.flip(kp, axis=-3))
    return Observation(obs.frames, kp, anchor)


def step_body(
    key: PRNGKeyArray, state: Body, obs: Observation, *, scenes: Body, static: Static
) -> tuple[Body, StepInfo]:
    """One frame with a tracked torso: the torso first (drawn with `fold_in(key, 101)`),
    then each arm, its shoulder a child of its place on the torso before and after."""
    torso_key = jax.random.fold_in(key, 101)
    filt = torso_filter(scenes, state.arms, static, obs)
    torso_state, _ = filt.step(torso_key, state.torso, obs)
    local = scenes.torso.local
    now = place(torso_state.estimates[0], local)
    before = place(state.torso.estimates[0], local)[: static.arms]
    anchors = jnp.stack([before, now[: static.arms]], 1)  # (arms, 2, 3)
    arms, info = step_arms(key, state.arms, obs, scenes=scenes.arms, static=static, anchors=anchors)
    return Body(torso_state, arms), info._replace(torso=now)


def run_chunk(
    key: PRNGKeyArray,
    state: FilterState,
    frames: UInt32[Array, "chunk views height width"],
    keypoints: Float[Array, "chunk views people 2 3 3"] | None,
    frame_indices: Int[Array, " chunk"],
    valid: Bool[Array, " chunk"],
    scene: Scene,
    *,
    static: Static,
) -> tuple[FilterState, tuple[Float[Array, "chunk joints 3"], StepInfo]]:
    """Filter one chunk of packed frames (and their keypoints, None without) in one scan,
    padded frames masked by `valid`. With two arms, `state` and `scene` are stacked per arm
    and so are the estimates and diagnostics: (chunk, arms, K, 3) and (chunk, arms, K)."""
    step = partial(step_body if static.torso else step_arms, scenes=scene, static=static)
    return scan_frames(step, key, state, Observation(frames, keypoints), frame_indices, valid)


def step_arms(
    key: PRNGKeyArray,
    states: FilterState,
    obs: Observation,
    *,
    scenes: Scene,
    static: Static,
    anchors: Float[Array, "arms 2 3"] | None = None,
) -> tuple[FilterState, StepInfo]:
    """One frame of each arm in turn, each filtered on its own from its own scene (one arm:
    its filter's step itself).

    With two arms, a `lax.map` over the arms, not a `vmap`: the filter's branches
    (resampling, recovery) stay branches, and one arm's step is compiled once. The first
    arm uses the frame's key (the draws of a run of that arm alone, though not its track
    bit for bit: the map's body compiles apart, and a particle filter amplifies last-bit
    differences), arm a > 0 `fold_in(key, a)`. Each arm reads its own detections as the
    sequence's arm and the other arm's as the other; with a tracked torso, each its
    shoulder's place on it (`anchors`).
    """
    if static.arms == 1:
        arm_obs = obs if anchors is None else arm_observation(obs, 0, anchors[0])
        return make_filter(scenes, static).step(key, states, arm_obs)
    keys = jnp.stack([key] + [jax.random.fold_in(key, a) for a in range(1, static.arms)])

    def one(inputs):
        arm, arm_key, state, scene, anchor = inputs
        arm_obs = arm_observation(obs, arm, anchor)
        return make_filter(scene, static).step(arm_key, state, arm_obs)

    return lax.map(one, (jnp.arange(static.arms), keys, states, scenes, anchors))


# XLA's CPU compilation options of both programs. Without the fusion emitters the chunk
# program compiles in 60-75 % of the time (3.0-3.6 s instead of 4.0-5.3 at the defaults
# with one view) and runs its frames about 1.4 times as long; the first call's budget is the
# one the emitters miss by more, and `Compile.fast_frames` keeps them for the chunk program.
# Without the YNNPACK fusions (offloaded reductions: the shoulder template's alone took a
# quarter of a one-view frame) the frames take 20-30 % less time either way, for the same
# compilation (docs/records/2026-12-20-first-call-pipelined.md). These are experimental XLA
# flags: one this jaxlib does not know is left out rather than failing every compilation.
COMPILER_OPTIONS = {
    "xla_cpu_use_fusion_emitters": False,
    "xla_cpu_experimental_ynn_fusion_type": "",
}


# The start program runs once a sequence: compiled without LLVM's optimisations it takes
# about 0.2 s less (0.35 s instead of 0.56 alone, and it compiles beside the chunk program's
# tracing on the first call), and runs in 1.4 ms instead of 0.7
# (docs/records/2026-12-20-where-compilation-goes.md). So does the backward pass's last
# frame (`once_options`).
START_OPTIONS = {"xla_backend_optimization_level": 0}


@functools.cache
def compiler_options(fast_frames: bool = False, start: bool = False) -> dict[str, Any]:
    """The programs' compiler options (`COMPILER_OPTIONS`, with the fusion emitters for
    `fast_frames`, and `START_OPTIONS` for the start program), those this jaxlib knows."""
    wanted = {**COMPILER_OPTIONS, "xla_cpu_use_fusion_emitters": fast_frames}
    if start:
        wanted.update(START_OPTIONS)
    # One probe for every option of both programs (each probe compiles a small program); one
    # by one if one is unknown.
    if _known_options(tuple({**COMPILER_OPTIONS, **START_OPTIONS}.items())):
        return wanted
    return {name: value for name, value in wanted.items() if _known_options(((name, value),))}


def once_options() -> tuple[tuple[str, Any], ...]:
    """The compiler options of a program that runs once a sequence (the start program's,
    also the backward pass's last frame), as hashable items."""
    return tuple(compiler_options(start=True).items())


@functools.cache
def _known_options(options: tuple[tuple[str, Any], ...]) -> bool:
    try:
        jax.jit(lambda x: x + 1.0).lower(np.float32(0.0)).compile(dict(options))
    except Exception as e:  # JaxRuntimeError: INVALID_ARGUMENT: No such compile option
        if "No such compile option" in str(e):
            return False
        raise
    return True


def sequence_key(seed: int) -> np.ndarray | jax.Array:
    """`jax.random.PRNGKey(seed)` (0 <= seed < 2^64), built on the host for the default
    threefry keys: `PRNGKey` compiles two small programs at its first call, 0.1-0.15 s of a
    first call."""
    if jax.config.jax_default_prng_impl == "threefry2x32":
        return np.array([seed >> 32, seed & 0xFFFFFFFF], np.uint32)
    return jax.random.PRNGKey(seed)


class _Program:
    """A program jitted for the compiler options its `Static` asks for (`compiler_options`:
    the chunk program follows `Compile.fast_frames`, the start program has its own), each
    created at its first use; called and traced as the jitted function."""

    def __init__(self, fun, fast=lambda static: False, start=False, **jit_kwargs):
        self._fun, self._fast, self._start, self._kwargs = fun, fast, start, jit_kwargs
        self._jits: dict[bool, Any] = {}
        self._lock = threading.Lock()  # streams on several host threads share one jit

    def jitted(self, static: Static):
        fast = self._fast(static)
        with self._lock:
            if fast not in self._jits:
                self._jits[fast] = jax.jit(
                    self._fun,
                    static_argnames="static",
                    compiler_options=compiler_options(fast, self._start),
                    **self._kwargs,
                )
            return self._jits[fast]

    def __call__(self, *args, static: Static, **kwargs):
        return self.jitted(static)(*args, static=static, **kwargs)

    def trace(self, *args, static: Static, **kwargs):
        return self.jitted(static).trace(*args, static=static, **kwargs)


start_jit = _Program(start, start=True)
run_chunk_jit = _Program(
    run_chunk, fast=lambda static: static.settings.compile.fast_frames, donate_argnames="state"
)


@functools.cache
def point_estimator(settings: Settings):
    """The backward pass's estimate of a joint from its smoothed cloud: the forward
    estimator's (`Settings.estimator`), one function per setting so its program compiles
    once."""
    e = settings.estimator
    if e.kind == "mode":
        return partial(weighted_mode, bandwidth=e.bandwidth, steps=e.steps)
    return weighted_mean


def anchors(
    scene: Scene, static: Static
) -> tuple[Float[Array, "... joints 3"], Float[Array, "... joints"]]:
    """The arm model's (centres, radii) for the backward pass (`ArmModel.anchors`), per arm
    with two."""

    def one(scene):
        return ArmModel(scene, static.settings, static.chain, static.keypoints).anchors()

    return one(scene) if static.arms == 1 else jax.vmap(one)(scene)


anchors_jit = jax.jit(anchors, static_argnames="static")
