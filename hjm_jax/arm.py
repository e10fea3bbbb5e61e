"""The arm model: the seed's dynamics and colour-histogram likelihood as a `ChainModel`.

Tracked joints are the shoulder, elbow and wrist with `root="tracked"`, or the elbow and wrist
with the shoulder fixed at its initial position (`root="fixed"`, the seed's eq. 13). The
likelihood sums over camera views; every kernel is written for one particle and one view and
`vmap`ped here, at the model's boundary.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Float, UInt32

from . import appearance
from .base import ChainModel
from .calibration import Camera
from .camera import project
from .dynamics import init_velocity, propagate, update_velocity
from .kinematics import sphere_project
from .settings import Settings

# Appearance regions, each with a reference histogram per view taken at frame 0.
PATCH, UPPER_ARM, FOREARM = 0, 1, 2
# References are sampled this many times more densely (per direction) than particles' regions.
REFERENCE_DENSITY = 3


class Scene(NamedTuple):
    """Per-sequence arrays the arm model reads (traced, so new sequences do not recompile).

    Attributes:
        cameras: the views, stacked (arrays with a leading view axis V).
        references: (V, 3, bins^3) reference histograms of shoulder patch, upper arm, forearm.
        bones: (2,) upper-arm and forearm lengths, mm.
        shoulder: (3,) the initial shoulder, the fixed root of `root="fixed"`.
        root_scale: (3, 3) Cholesky factor of a tracked shoulder's proposal covariance.
    """

    cameras: Camera
    references: Float[Array, "views 3 cells"]
    bones: Float[Array, " 2"]
    shoulder: Float[Array, " 3"]
    root_scale: Float[Array, "3 3"]


def _size(camera: Camera) -> Float[Array, " 2"]:
    return jnp.stack([camera.width, camera.height])


def _histogram(settings, image, camera, xs, ys, weights, kind=None):
    """A region's histogram; the soft one samples bilinearly so positions get gradients."""
    kind = kind or settings.histogram
    return appearance.region_histogram(
        image,
        _size(camera),
        xs,
        ys,
        weights,
        bins=settings.bins,
        kind=kind,
        bandwidth=settings.bandwidth,
        interpolation="bilinear" if kind == "soft" else settings.interpolation,
    )


def _region_similarity(settings, image, camera, reference, points, kind=None):
    xs, ys, weights = points
    hist = _histogram(settings, image, camera, xs, ys, weights, kind)
    return appearance.bhattacharyya(hist, reference)


def limb_points(settings: Settings, camera: Camera, start, end, density: int = 1):
    """Sample points (xs, ys, weights) of the limb rectangle between two 3D joints, and
    whether both joints are visible."""
    a, va = project(camera, start)
    b, vb = project(camera, end)
    pts = appearance.rectangle_points(
        a,
        b,
        height=settings.arm_height,
        n_along=settings.samples_along * density,
        n_across=settings.samples_across * density,
    )
    return pts, va & vb


def patch_points(settings: Settings, camera: Camera, point, density: int = 1):
    """Sample points (xs, ys, weights) of the square around a joint's projection, and
    visibility."""
    c, visible = project(camera, point)
    pts = appearance.square_points(c, side=settings.patch_size, n=settings.patch_samples * density)
    return pts, visible


def limb_similarity(
    settings: Settings,
    image: UInt32[Array, "height width"],
    camera: Camera,
    reference: Float[Array, " cells"],
    start: Float[Array, " 3"],
    end: Float[Array, " 3"],
    kind: str | None = None,
) -> Float[Array, ""]:
    """Bhattacharyya similarity of one limb rectangle in one view (0 if not visible)."""
    pts, visible = limb_points(settings, camera, start, end)
    sim = _region_similarity(settings, image, camera, reference, pts, kind)
    return jnp.where(visible, sim, 0.0)


def patch_similarity(
    settings: Settings,
    image: UInt32[Array, "height width"],
    camera: Camera,
    reference: Float[Array, " cells"],
    point: Float[Array, " 3"],
    kind: str | None = None,
) -> Float[Array, ""]:
    """Similarity of the square patch around one joint's projection in one view."""
    pts, visible = patch_points(settings, camera, point)
    sim = _region_similarity(settings, image, camera, reference, pts, kind)
    return jnp.where(visible, sim, 0.0)


def reference_histograms(
    settings: Settings,
    frames: UInt32[Array, "views height width"],
    cameras: Camera,
    pose: Float[Array, "3 3"],
) -> Float[Array, "views 3 cells"]:
    """Reference histograms of the three regions in every view, from frame 0 and its pose."""

    def one_view(image, camera):
        regions = [
            patch_points(settings, camera, pose[0], REFERENCE_DENSITY),
            limb_points(settings, camera, pose[0], pose[1], REFERENCE_DENSITY),
            limb_points(settings, camera, pose[1], pose[2], REFERENCE_DENSITY),
        ]
        return jnp.stack([_histogram(settings, image, camera, *pts) for pts, _ in regions])

    return jax.vmap(one_view)(frames, cameras)


def root_scale_tril(
    settings: Settings, camera_rotation: Float[Array, "3 3"]
) -> Float[Array, "3 3"]:
    """Cholesky factor of the shoulder proposal: wide across the first view, narrow along it."""
    std = jnp.sqrt(
        jnp.array(
            [settings.root_sigma_across, settings.root_sigma_across, settings.root_sigma_along],
            jnp.float32,
        )
    )
    # Covariance R^T diag(s^2) R; R^T diag(s) is a square root of it (lower-triangularity is
    # not needed by `propagate`).
    return camera_rotation.T * std[None, :]


def likelihood_weights(settings: Settings, root: str) -> tuple[tuple[float, ...], float]:
    """Total weight of the similarity terms, per view: of each tracked joint's factor (HJM)
    and of the whole arm's likelihood (naive)."""
    if root == "tracked":
        return (1.0 + settings.patch_weight, 1.0, 1.0), settings.patch_weight + 2.0
    return (1.0, 1.0), 2.0


def make_arm_model(scene: Scene, settings: Settings, *, root: str) -> ChainModel:
    """The arm as a `ChainModel` for `root="tracked"` (K = 3) or `root="fixed"` (K = 2)."""
    tracked_root = root == "tracked"
    first = 0 if tracked_root else 1  # arm joint of tracked joint 0
    parents = (-1, 0, 1) if tracked_root else (-1, 0)
    num_views = scene.references.shape[0]
    scale = settings.likelihood_scale
    step_tril = jnp.diag(jnp.sqrt(jnp.asarray(settings.sigma, jnp.float32)))
    optical_axis = scene.cameras.R[0, 2]
    depth_gain = settings.depth_velocity_gain if num_views == 1 else 1.0

    def relative_mean(dynamics, j):
        """Joint j's predicted velocity relative to its parent (depth damped in one view)."""
        mean = dynamics.mean[j]
        return mean - (1.0 - depth_gain) * (mean @ optical_axis) * optical_axis

    def views(fn, frames, *args):
        """Sum over views of `fn(image, camera, references_of_view, *args)`."""
        return jnp.sum(
            jax.vmap(lambda im, cam, ref: fn(im, cam, ref, *args))(
                frames, scene.cameras, scene.references
            )
        )

    def upper(frames, shoulder, elbow):
        return views(
            lambda im, cam, ref, a, b: limb_similarity(settings, im, cam, ref[UPPER_ARM], a, b),
            frames,
            shoulder,
            elbow,
        )

    def fore(frames, elbow, wrist):
        return views(
            lambda im, cam, ref, a, b: limb_similarity(settings, im, cam, ref[FOREARM], a, b),
            frames,
            elbow,
            wrist,
        )

    def patch(frames, shoulder):
        return views(
            lambda im, cam, ref, a: patch_similarity(settings, im, cam, ref[PATCH], a),
            frames,
            shoulder,
        )

    joint_weights, joint_weight = likelihood_weights(settings, root)

    def from_similarity(similarity, weight):
        """log p(z | x) = -scale * sum over terms and views of weight * (1 - similarity)."""
        return -scale * (num_views * weight - similarity)

    def init_dynamics(estimates):
        return init_velocity(estimates, settings.ar_history)

    def update_dynamics(dynamics, estimates, lost):
        new = update_velocity(
            dynamics,
            estimates,
            parents,
            model=settings.velocity,
            ridge=settings.ar_ridge,
            max_root=settings.ar_max_root,
            max_speed=settings.max_speed,
        )
        # A lost joint holds still: no velocity is predicted for it, and its lost frames'
        # motion (not observed) stays out of the history the velocity model is fitted on.
        return new._replace(
            history=jnp.where(lost[None, :, None], dynamics.history, new.history),
            mean=jnp.where(lost[:, None], 0.0, new.mean),
        )

    def propose(key, j, x_prev, parent_prev, parent_now, dynamics, spread):
        arm_joint = j + first
        if arm_joint == 0:
            return propagate(key, x_prev, relative_mean(dynamics, j), spread * scene.root_scale)
        if parent_now is None:  # the elbow below a fixed shoulder
            x = propagate(key, x_prev, relative_mean(dynamics, j), spread * step_tril)
            centre = jnp.broadcast_to(scene.shoulder, x.shape)
        else:  # moves with its parent, plus its own relative velocity
            x = propagate(
                key,
                x_prev,
                parent_now - parent_prev + relative_mean(dynamics, j),
                spread * step_tril,
            )
            centre = parent_now
        radius = scene.bones[arm_joint - 1]
        return jax.vmap(sphere_project, in_axes=(0, 0, None))(x, centre, radius)

    def root_hint(x, dynamics):
        """The elbow predicted for a shoulder particle: moved with it, on its sphere."""
        elbow = dynamics.previous[1] + (x - dynamics.previous[0]) + dynamics.mean[1]
        return sphere_project(elbow, x, scene.bones[0])

    def log_likelihood(j, x, parent_now, dynamics, obs):
        arm_joint = j + first
        if arm_joint == 0:

            def one(p):
                sim = settings.patch_weight * patch(obs, p) + upper(obs, p, root_hint(p, dynamics))
                return sim

            sim = jax.vmap(one)(x)
        elif arm_joint == 1:
            parent = jnp.broadcast_to(scene.shoulder, x.shape) if parent_now is None else parent_now
            sim = jax.vmap(upper, in_axes=(None, 0, 0))(obs, parent, x)
        else:
            sim = jax.vmap(fore, in_axes=(None, 0, 0))(obs, parent_now, x)
        return from_similarity(sim, joint_weights[j])

    def joint_log_likelihood(x, dynamics, obs):
        def one(pose):
            if tracked_root:
                shoulder, elbow, wrist = pose[0], pose[1], pose[2]
                sim = settings.patch_weight * patch(obs, shoulder)
            else:
                shoulder, elbow, wrist = scene.shoulder, pose[0], pose[1]
                sim = 0.0
            return sim + upper(obs, shoulder, elbow) + fore(obs, elbow, wrist)

        if x.shape[0] <= settings.block_size:
            sim = jax.vmap(one)(x)
        else:  # bound the memory of N^K particles' samples and histograms
            sim = lax.map(one, x, batch_size=settings.block_size)
        return from_similarity(sim, joint_weight)

    def estimate(j, mean, parent_estimate):
        arm_joint = j + first
        if arm_joint == 0 or not settings.project_estimate:
            return mean
        centre = scene.shoulder if parent_estimate is None else parent_estimate
        return sphere_project(mean, centre, scene.bones[arm_joint - 1])

    lost_below = tuple(
        float(from_similarity(num_views * settings.lost_similarity * w, w)) for w in joint_weights
    )
    return ChainModel(
        parents=parents,
        init_dynamics=init_dynamics,
        update_dynamics=update_dynamics,
        propose=propose,
        log_likelihood=log_likelihood,
        joint_log_likelihood=joint_log_likelihood,
        estimate=estimate,
        lost_below=lost_below,
        joint_lost_below=float(
            from_similarity(num_views * settings.lost_similarity * joint_weight, joint_weight)
        ),
    )


def similarity_of(max_log_likelihood, settings: Settings, num_views: int, weight: float):
    """Mean Bhattacharyya similarity behind a log-likelihood (for diagnostics)."""
    return 1.0 + max_log_likelihood / (settings.likelihood_scale * num_views * weight)
