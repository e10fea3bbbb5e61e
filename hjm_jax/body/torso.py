"""The torso as the root of the hierarchy: a rigid body whose particles carry the shoulders.

A torso pose is six numbers, a centre c (mm) and a rotation vector w (rad, Rodrigues): the
torso's points, known at frame 0, are at `c + R(w) (p0 - c0)`, c0 the mean of the points
known at frame 0, so the pose at frame 0 is (c0, 0). Its points are four slots: this arm's
shoulder (the first arm's, with both arms), the other shoulder, the neck and the pelvis;
init.json gives the ones it has (`joints.torso_names`), the others are masked.

`TorsoModel` is a `ChainModel` of one joint, run through the HJM filter before the arms:
its particles drift by the torso's last motion (damped) plus a random walk in both the
centre and the rotation vector, and are weighted by what the torso offers: the body's
rectangle from neck to pelvis against its frame-0 colour histogram, and each arm's shoulder
factor (its template, edges and keypoints) at the shoulder the pose carries. Each arm's
shoulder is then a child of its anchor on the torso: it moves with it and is held near it
(`Torso.shrug_std`), the elbow and wrist hang on it as before.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, PRNGKeyArray, UInt32

from hjm_jax.arm import appearance
from hjm_jax.arm.projection import project
from hjm_jax.arm.regions import view_sizes
from hjm_jax.data.calibration import Camera
from hjm_jax.filters.base import JointContext, Scored, weighted_mean
from hjm_jax.settings import Histogram, Torso

# The torso's point slots (`joints.torso_names`): the sequence's (first) arm's shoulder, the
# other shoulder, the neck, the pelvis.
NECK, PELVIS = 2, 3
# The body rectangle's samples: along the spine, across it.
ALONG, ACROSS = 12, 6


def rotation_matrix(w: Float[Array, " 3"]) -> Float[Array, "3 3"]:
    """Rodrigues' formula, R = I + sin(t)/t [w]x + (1 - cos(t))/t^2 [w]x^2 with t = |w|,
    by its Taylor series near 0 (smooth there, and its gradient finite)."""
    t2 = jnp.sum(w * w)
    small = t2 < 1e-8
    t = jnp.sqrt(jnp.where(small, 1.0, t2))
    a = jnp.where(small, 1.0 - t2 / 6.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - t2 / 24.0, (1.0 - jnp.cos(t)) / jnp.where(small, 1.0, t2))
    zero = jnp.zeros((), w.dtype)
    k = jnp.stack(
        [
            jnp.stack([zero, -w[2], w[1]]),
            jnp.stack([w[2], zero, -w[0]]),
            jnp.stack([-w[1], w[0], zero]),
        ]
    )
    return jnp.eye(3, dtype=w.dtype) + a * k + b * (k @ k)


def place(pose: Float[Array, " 6"], local: Float[Array, "points 3"]) -> Float[Array, "points 3"]:
    """World positions of the torso's points (`local`: each less c0) at `pose` (c, w)."""
    return pose[:3] + local @ rotation_matrix(pose[3:]).T


def torso_frame(points: Float[Array, "4 3"], known: Bool[Array, " 4"], xp=jnp):
    """(c0 (3,), local (4, 3)): the known points' mean and each slot less it (zeros where
    unknown); in NumPy with `xp=np`."""
    c0 = xp.where(known[:, None], points, 0.0).sum(0) / known.sum(dtype=points.dtype)
    return c0, xp.where(known[:, None], points - c0, 0.0)


class TorsoScene(NamedTuple):
    """Per-sequence arrays of the torso (traced).

    Attributes:
        local: (4, 3) each slot's point less c0 (`torso_frame`).
        known: (4,) which slots init.json gave.
        start: (6,) the pose at frame 0, (c0, 0).
        reference: (V, bins^3) the body rectangle's colour histogram at frame 0 per view.
        has_body: whether the neck and pelvis are both known (the rectangle is scored).
        width: the body rectangle's width, mm.
    """

    local: Float[Array, "4 3"]
    known: Bool[Array, " 4"]
    start: Float[Array, " 6"]
    reference: Float[Array, "views cells"]
    has_body: Bool[Array, ""]
    width: Float[Array, ""]


class TorsoState(NamedTuple):
    """The torso's estimate at the previous frame and its predicted motion (6,)."""

    previous: Float[Array, " 6"]
    motion: Float[Array, " 6"]


def body_histograms(
    histogram: Histogram,
    frames: UInt32[Array, "views height width"],
    cameras: Camera,
    points: Float[Array, "4 3"],
    width: Float[Array, ""],
) -> tuple[Float[Array, "views cells"], Bool[Array, " views"]]:
    """In every view the colour histogram of the body rectangle (neck to pelvis, `width` mm
    wide at its middle's depth), and in which views both ends are in front of the camera."""

    def one(frame, camera):
        uv, visible = jax.vmap(project, (None, 0))(camera, points)
        depth = points @ camera.R[2] + camera.t[2]
        mid = 0.5 * (depth[NECK] + depth[PELVIS])
        height = width * camera.K[0, 0] / jnp.maximum(mid, 1.0)
        xs, ys, w = appearance.rectangle_points(
            uv[NECK], uv[PELVIS], height=height, n_along=ALONG, n_across=ACROSS
        )
        size = view_sizes(camera).astype(jnp.float32)
        hist = appearance.region_histogram(
            frame,
            size,
            xs,
            ys,
            w,
            bins=histogram.bins,
            kind=histogram.kind,
            bandwidth=histogram.bandwidth,
            interpolation=histogram.interpolation,
        )
        return hist, visible[NECK] & visible[PELVIS]

    return jax.vmap(one)(frames, cameras)


def make_torso_scene(
    settings_torso: Torso,
    histogram: Histogram,
    frame0: UInt32[Array, "views height width"],
    cameras: Camera,
    local: Float[Array, "4 3"],
    known: Bool[Array, " 4"],
    c0: Float[Array, " 3"],
) -> TorsoScene:
    """The torso's scene from frame 0: the body's reference histograms at the given pose."""
    start = jnp.concatenate([c0, jnp.zeros(3, c0.dtype)]).astype(jnp.float32)
    width = jnp.asarray(settings_torso.width, jnp.float32)
    reference, _ = body_histograms(histogram, frame0, cameras, place(start, local), width)
    return TorsoScene(
        local.astype(jnp.float32),
        known,
        start,
        reference,
        known[NECK] & known[PELVIS],
        width,
    )


class TorsoModel:
    """The torso as a `ChainModel` of one joint (a 6-vector, `place`).

    `shoulder_scores(anchors)` gives, for (arms, P, 3) shoulders carried by P torso
    particles, each arm's shoulder factor as (P,) log-likelihoods summed over the arms
    (the arms' own terms, scored as the arm model scores a shoulder).
    """

    parents = (-1,)

    def __init__(
        self,
        scene: TorsoScene,
        settings_torso: Torso,
        histogram: Histogram,
        cameras: Camera,
        view_weights: Float[Array, " views"],
        scale: Float[Array, ""],
        shoulder_scores: Callable[[Float[Array, "arms particles 3"]], Array],
        slots: tuple[int, ...],
    ):
        self.scene, self.torso, self.histogram = scene, settings_torso, histogram
        self.cameras, self.view_weights, self.scale = cameras, view_weights, scale
        self.shoulder_scores, self.slots = shoulder_scores, slots
        self.lost_similarity = jnp.float32(-jnp.inf)  # the torso is never flagged lost
        t = settings_torso
        # The centre's noise: `position_std` across the first view, `depth_std` along it
        # (a shoulder's proposal is shaped alike); with one view its predicted motion along
        # the view is dropped (a velocity there is noise the image cannot check).
        rotation = cameras.R[0]
        std = jnp.asarray([t.position_std, t.position_std, t.depth_std], jnp.float32)
        self.position_tril = rotation.T * std[None, :]
        self.axis = rotation[2]
        self.one_view = cameras.R.shape[0] == 1

    def init_state(self, estimates: Float[Array, "1 6"]) -> TorsoState:
        return TorsoState(estimates[0], jnp.zeros_like(estimates[0]))

    def update_state(self, state: TorsoState, estimates, lost, obs) -> TorsoState:
        """The torso's motion of the last frame, damped by `velocity_gain`, the centre's
        speed capped at `max_speed`."""
        motion = self.torso.velocity_gain * (estimates[0] - state.previous)
        centre = motion[:3]
        if self.one_view:
            centre = centre - (centre @ self.axis) * self.axis
        speed = jnp.linalg.norm(centre)
        centre = centre * jnp.minimum(1.0, self.torso.max_speed / jnp.maximum(speed, 1e-6))
        return TorsoState(estimates[0], motion.at[:3].set(centre))

    def predict(self, ctx: JointContext, x):
        return x + ctx.model_state.motion

    def perturb(self, key: PRNGKeyArray, ctx: JointContext, x, spread):
        z = jax.random.normal(key, x.shape, x.dtype)
        centre = z[:, :3] @ self.position_tril.T
        turn = self.torso.rotation_std * z[:, 3:]
        return x + spread * jnp.concatenate([centre, turn], axis=1)

    def propose(self, key: PRNGKeyArray, ctx: JointContext, means, spread):
        return self.perturb(key, ctx, means, spread), jnp.zeros(means.shape[0], means.dtype)

    def points(self, x: Float[Array, "particles 6"]) -> Float[Array, "particles 4 3"]:
        return jax.vmap(place, in_axes=(0, None))(x, self.scene.local)

    def body_scores(self, frames, points) -> tuple[Array, Array]:
        """(P,) the body rectangle's log-likelihood at each particle's points (P, 4, 3),
        -scale body_weight sum_v w_v (1 - rho_v), rho against its frame-0 histogram, and
        its mean similarity over the views."""
        scene = self.scene

        def one(points):
            hist, seen = body_histograms(self.histogram, frames, self.cameras, points, scene.width)
            sim = appearance.bhattacharyya(hist, scene.reference)
            w = jnp.where(seen, self.view_weights, 0.0)
            cost = self.torso.body_weight * jnp.sum(w * (1.0 - sim))
            return -self.scale * cost, jnp.sum(w * sim) / jnp.maximum(jnp.sum(w), 1e-6)

        ll, sim = jax.vmap(one)(points)
        on = scene.has_body
        return jnp.where(on, ll, 0.0), jnp.where(on, sim, 1.0)

    def score(self, ctx: JointContext, x) -> Scored:
        points = self.points(x)  # (P, 4, 3)
        anchors = jnp.stack([points[:, s] for s in self.slots])  # (arms, P, 3)
        ll_body, sim = self.body_scores(ctx.obs.frames, points)
        return Scored(ll_body + self.shoulder_scores(anchors), sim)

    def estimate(self, ctx: JointContext, log_weights, x):
        return weighted_mean(log_weights, x)

    def refine(self, ctx: JointContext, estimate):
        return estimate, jnp.zeros((), estimate.dtype)
