"""Image-driven proposals (Isard and Blake's ICONDENSATION): particles drawn where the image
says a joint may be, lifted onto its bone-length sphere, with the density of the draw.

Where the velocity model cannot follow (a jab, a throw, a limb lost a few frames ago), the
hand's colour still shows where the wrist is. A grid of cells over the image window the
joint can reach (its bone's length around the parent's projection) is scored by the
back-projection of a reference histogram; cells are drawn by their scores, a pixel uniformly
inside each, and the pixel's ray is met with the sphere around the parent: it meets it at two
depths and both are kept (one at random per particle), which is how one view can still choose
between a limb and its mirror image later.

The density of the draw, `log_density`, is known for any point on the sphere, so the filter
can weight every particle by prior / proposal (a mixture of the dynamics and this) and stay
a proper importance sampler. Written for one view (the first) and one joint.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Float, PRNGKeyArray, UInt32

from hjm_jax.arm import appearance
from hjm_jax.arm.projection import project
from hjm_jax.data.calibration import Camera
from hjm_jax.settings import Proposal


class Window(NamedTuple):
    """The grid of cells a proposal draws from: cells (G, G) of `step` px from `origin`, and
    each cell's log-probability (-inf where its ray misses the sphere)."""

    origin: Float[Array, " 2"]
    step: Float[Array, ""]
    log_prob: Float[Array, "grid grid"]


def pixel_ray(camera: Camera, uv: Float[Array, " 2"], iterations: int = 8):
    """The camera centre and the unit world direction of the ray through pixel `uv` (skew
    and distortion undone, the distortion by fixed-point iteration as cv2.undistortPoints)."""
    K, dist = camera.K, camera.dist
    yd = (uv[1] - K[1, 2]) / K[1, 1]
    xd = (uv[0] - K[0, 2] - K[0, 1] * yd) / K[0, 0]
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]

    def step(_, xy):
        x, y = xy
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return (xd - dx) / radial, (yd - dy) / radial

    x, y = lax.fori_loop(0, iterations, step, (xd, yd))
    d_cam = jnp.stack([x, y, jnp.ones_like(x)])
    d = camera.R.T @ d_cam
    centre = -camera.R.T @ camera.t
    return centre, d / jnp.linalg.norm(d)


def ray_sphere(origin, direction, centre, radius):
    """Distances along a unit ray to its two meetings with a sphere (near, far), and whether
    it meets it at all (if not, both are the distance of the closest approach)."""
    oc = origin - centre
    b = jnp.dot(direction, oc)
    disc = b * b - (jnp.dot(oc, oc) - radius * radius)
    root = jnp.sqrt(jnp.maximum(disc, 0.0))
    return -b - root, -b + root, disc >= 0.0


def window(
    proposal: Proposal,
    bins: int,
    camera: Camera,
    frame: UInt32[Array, "height width"],
    reference: Float[Array, " cells"],
    centre: Float[Array, " 3"],
    radius: Float[Array, ""],
) -> Window:
    """Score the cells of the window the joint can reach in this view.

    Each cell's score is the mean over a 3x3 pattern of its pixels of sqrt(reference bin)
    (the back-projection of the reference histogram); log-probabilities are
    `proposal.image_sharpness` x score, normalised over the cells whose centre ray meets the sphere.
    """
    grid = proposal.image_grid
    c_uv, _ = project(camera, centre)
    z = jnp.maximum(jnp.dot(camera.R[2], centre) + camera.t[2], 1.0)
    reach = 1.1 * radius * camera.K[0, 0] / z
    step = 2.0 * reach / grid
    origin = c_uv - reach
    offsets = (jnp.arange(grid, dtype=jnp.float32) + 0.5) * step
    cx, cy = origin[0] + offsets[None, :], origin[1] + offsets[:, None]
    cx, cy = jnp.broadcast_to(cx, (grid, grid)), jnp.broadcast_to(cy, (grid, grid))
    pattern = (jnp.arange(3, dtype=jnp.float32) - 1.0) * (step / 3.0)
    px, py = jnp.meshgrid(pattern, pattern)
    xs = cx[..., None] + px.reshape(-1)  # (G, G, 9): a 3x3 pattern in every cell
    ys = cy[..., None] + py.reshape(-1)
    size = jnp.stack([camera.width, camera.height])
    words, inside = appearance.sample_words(frame, size, xs.reshape(-1), ys.reshape(-1))
    bins = appearance.word_bins(words, bins)
    value = jnp.where(inside, jnp.sqrt(reference[bins]), 0.0).reshape(grid, grid, 9).mean(-1)

    def meets(u, v):
        o, d = pixel_ray(camera, jnp.stack([u, v]))
        return ray_sphere(o, d, centre, radius)[2]

    ok = jax.vmap(jax.vmap(meets))(cx, cy) & (value > 0)
    logits = jnp.where(ok, proposal.image_sharpness * value, -jnp.inf)
    norm = jax.nn.logsumexp(jnp.where(ok, logits, -1e30))
    return Window(origin, step, jnp.where(ok, logits - norm, -jnp.inf))


def draw(
    key: PRNGKeyArray,
    camera: Camera,
    win: Window,
    centre: Float[Array, " 3"],
    radius: Float[Array, ""],
    num: int,
) -> Float[Array, "num 3"]:
    """`num` points on the sphere: a cell by its probability, a pixel uniformly in it, the
    near or the far meeting of its ray (evenly)."""
    grid = win.log_prob.shape[0]
    k_cell, k_pixel, k_branch = jax.random.split(key, 3)
    flat = jnp.where(jnp.isfinite(win.log_prob), win.log_prob, -1e30).reshape(-1)
    cells = jax.random.categorical(k_cell, flat, shape=(num,))
    row, col = cells // grid, cells % grid
    jitter = jax.random.uniform(k_pixel, (num, 2), jnp.float32)
    uv = win.origin + (jnp.stack([col, row], -1).astype(jnp.float32) + jitter) * win.step
    far = jax.random.bernoulli(k_branch, 0.5, (num,))

    # On a cell's edge the ray may just miss: back onto the sphere.
    return jax.vmap(lift_to_sphere, (None, 0, 0, None, None))(camera, uv, far, centre, radius)


def log_density(
    camera: Camera,
    win: Window,
    centre: Float[Array, " 3"],
    points: Float[Array, "points 3"],
) -> Float[Array, " points"]:
    """Log density (per mm^2 of the sphere's surface) of `draw` at points on the sphere.

    Pixel density (cell probability / cell area) times the area the sphere's surface
    element covers in the image, f^2 |cos theta| / (d^2 cos^3 alpha) (theta between ray and
    surface normal, alpha between ray and optical axis, d the distance), halved for the
    branch. Distortion's own area change is left out (a few percent at these fields of
    view). -inf outside the window.
    """
    grid = win.log_prob.shape[0]
    uv, _ = jax.vmap(project, (None, 0))(camera, points)
    cell = jnp.floor((uv - win.origin) / win.step).astype(jnp.int32)
    inside = jnp.all((cell >= 0) & (cell < grid), axis=-1)
    cell = jnp.clip(cell, 0, grid - 1)
    log_cell = win.log_prob[cell[:, 1], cell[:, 0]]
    log_area = _log_area(camera, centre, points)
    out = log_cell - 2.0 * jnp.log(win.step) + log_area - jnp.log(2.0)
    return jnp.where(inside & jnp.isfinite(log_cell), out, -jnp.inf)


def log_dynamics_density(
    points: Float[Array, "points 3"],
    means: Float[Array, "particles 3"],
    centre: Float[Array, " 3"],
    radius: Float[Array, ""],
    scale_tril: Float[Array, "3 3"],
) -> Float[Array, " points"]:
    """Log density (per mm^2 of the sphere) of the dynamics proposal at points on the sphere:
    the mixture over particles of Gaussians of covariance L L^T (`scale_tril`, the noise
    `perturb` adds) around each predicted mean moved onto the sphere, each seen in the
    tangent plane there (good while the noise is small beside the bone)."""
    off = means - centre
    normal = off / jnp.maximum(jnp.linalg.norm(off, axis=-1, keepdims=True), 1e-6)
    on = centre + radius * normal
    basis = jax.vmap(tangent_basis)(normal)  # (N, 3, 2)
    cov = scale_tril @ scale_tril.T
    plane = jnp.einsum("nka,kl,nlb->nab", basis, cov, basis)  # (N, 2, 2)
    det = plane[:, 0, 0] * plane[:, 1, 1] - plane[:, 0, 1] * plane[:, 1, 0]
    inv = (
        jnp.stack(
            [
                jnp.stack([plane[:, 1, 1], -plane[:, 0, 1]], -1),
                jnp.stack([-plane[:, 1, 0], plane[:, 0, 0]], -1),
            ],
            -2,
        )
        / det[:, None, None]
    )
    d = points[:, None, :] - on[None, :, :]
    u = jnp.einsum("mnk,nka->mna", d, basis)
    # The offset along the normal (second order near the mean) keeps the far side of the
    # sphere, whose tangent offset is small too, from counting as near.
    along = jnp.einsum("mnk,nk->mn", d, normal)
    normal_variance = jnp.einsum("nk,kl,nl->n", normal, cov, normal)
    mahalanobis = jnp.einsum("mna,nab,mnb->mn", u, inv, u) + along**2 / normal_variance[None]
    log_k = -0.5 * mahalanobis - jnp.log(2.0 * jnp.pi) - 0.5 * jnp.log(det)[None, :]
    return jax.nn.logsumexp(log_k, axis=1) - jnp.log(float(means.shape[0]))


def tangent_basis(normal: Float[Array, " 3"]) -> Float[Array, "3 2"]:
    """Two orthonormal vectors (columns) perpendicular to the unit vector `normal`."""
    helper = jnp.where(jnp.abs(normal[2]) < 0.9, jnp.array([0.0, 0.0, 1.0]), jnp.eye(3)[0])
    first = jnp.cross(normal, helper)
    first = first / jnp.linalg.norm(first)
    return jnp.stack([first, jnp.cross(normal, first)], axis=-1)


def _log_area(camera: Camera, centre, points):
    """Log of the image area (px^2) per mm^2 of the sphere's surface at `points`:
    f^2 |cos theta| / (d^2 cos^3 alpha) (`log_density`)."""
    eye = -camera.R.T @ camera.t
    ray = points - eye
    dist = jnp.linalg.norm(ray, axis=-1)
    ray = ray / dist[:, None]
    normal = points - centre
    normal = normal / jnp.maximum(jnp.linalg.norm(normal, axis=-1, keepdims=True), 1e-6)
    cos_theta = jnp.maximum(jnp.abs(jnp.sum(ray * normal, -1)), 1e-3)
    cos_alpha = jnp.maximum(ray @ camera.R[2], 1e-3)
    return (
        2.0 * jnp.log(camera.K[0, 0])
        + jnp.log(cos_theta)
        - 2.0 * jnp.log(dist)
        - 3.0 * jnp.log(cos_alpha)
    )


def lift_to_sphere(camera: Camera, uv, is_far, centre, radius):
    """The near or far meeting of pixel `uv`'s ray with the sphere (where the ray misses
    it, the point of closest approach moved onto the sphere)."""
    o, d = pixel_ray(camera, uv)
    near_t, far_t, _ = ray_sphere(o, d, centre, radius)
    point = o + jnp.where(is_far, far_t, near_t) * d
    off = point - centre
    return centre + off * (radius / jnp.maximum(jnp.linalg.norm(off), 1e-6))


def keypoint_draw(
    key: PRNGKeyArray,
    camera: Camera,
    detection: Float[Array, " 2"],
    std_px: Float[Array, ""],
    centre: Float[Array, " 3"],
    radius: Float[Array, ""],
    num: int,
) -> Float[Array, "num 3"]:
    """`num` points on the sphere where a keypoint says the joint is: a pixel from a
    Gaussian of `std_px` around the detection, its ray's near or far meeting (evenly)."""
    k_pixel, k_branch = jax.random.split(key)
    uv = detection + std_px * jax.random.normal(k_pixel, (num, 2), jnp.float32)
    far = jax.random.bernoulli(k_branch, 0.5, (num,))
    return jax.vmap(lift_to_sphere, (None, 0, 0, None, None))(camera, uv, far, centre, radius)


def keypoint_log_density(
    camera: Camera,
    detection: Float[Array, " 2"],
    std_px: Float[Array, ""],
    centre: Float[Array, " 3"],
    points: Float[Array, "points 3"],
) -> Float[Array, " points"]:
    """Log density (per mm^2 of the sphere) of `keypoint_draw` at points on the sphere: the
    pixel's Gaussian times the image area per sphere area, halved for the branch (the
    far-side rays that miss the sphere are left out: a small share at a keypoint's std)."""
    return (
        _log_pixel(camera, detection, std_px, points)
        + _log_area(camera, centre, points)
        - jnp.log(2.0)
    )


def _log_pixel(camera: Camera, detection, std_px, points) -> Float[Array, " points"]:
    """Log density (per px^2) of a Gaussian of `std_px` about the detection, at the points'
    projections."""
    uv, _ = jax.vmap(project, (None, 0))(camera, points)
    d2 = jnp.sum((uv - detection) ** 2, -1)
    return -0.5 * d2 / (std_px * std_px) - jnp.log(2.0 * jnp.pi * std_px * std_px)
