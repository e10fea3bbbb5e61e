"""Regions: where a term samples the image, for one arm pose in every view.

A region kind's sampler takes the region's settings, the (n, 2) projections of the term's
joints in one view and the limb's apparent width (px), and returns sample points and kernel
weights (`SAMPLERS`; the kind's static facts are `hjm_jax.settings.REGION_KINDS`). Regions
are sized by each limb's width, measured off frame 0 (`measure_widths`) and with several
views following its depth (`region_widths`).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, UInt32

from hjm_jax.arm import appearance
from hjm_jax.arm.projection import project
from hjm_jax.data.calibration import Camera
from hjm_jax.settings import REGION_KINDS, Histogram, Regions, Term

# References are sampled this many times more densely (per direction) than particles' regions.
REFERENCE_DENSITY = 3


Points = tuple[Float[Array, " samples"], Float[Array, " samples"], Float[Array, " samples"]]


class Geometry(NamedTuple):
    """How large the limbs look: per view, each limb's apparent width at frame 0 (px) and
    the joints' depths at frame 0 (mm), so regions can follow a limb's depth (traced)."""

    widths: Float[Array, "views 2"]  # upper arm, forearm
    depths0: Float[Array, "views 3"]  # shoulder, elbow, wrist


def limb_of(term: Term) -> int:
    """The limb whose width sizes a term's region: the limb ending at its lowest joint (the
    upper arm for the shoulder)."""
    return max(max(term.joints) - 1, 0)


def patch_region(regions: Regions, uv, width, density: int = 1) -> Points:
    """The seed's square around a joint's projection (fixed size, px)."""
    del width
    return appearance.square_points(
        uv[0], side=regions.patch_size, n=regions.patch_samples * density
    )


def limb_region(regions: Regions, uv, width, density: int = 1) -> Points:
    """The limb rectangle from the parent's projection to the child's, `limb_fill` of the
    limb's width (the seed: ArmHeight)."""
    return appearance.rectangle_points(
        uv[0],
        uv[1],
        height=regions.limb_fill * width,
        n_along=regions.samples_along * density,
        n_across=regions.samples_across * density,
    )


def disc_region(regions: Regions, uv, width, density: int = 1) -> Points:
    """A disc around the joint's projection, `disc_scale` of its limb's width in radius: the
    hand at the wrist, the elbow's junction at the elbow. Pins where the limb ends."""
    radius = regions.disc_scale * width
    xs, ys, w = appearance.square_points(
        uv[0], side=2.0 * radius, n=regions.patch_samples * density
    )
    r2 = ((xs - uv[0, 0]) ** 2 + (ys - uv[0, 1]) ** 2) / jnp.maximum(radius * radius, 1e-6)
    return xs, ys, jnp.where(r2 <= 1.0, w, 0.0)


def _direction(uv):
    """Unit vector from the parent's projection to the child's, and its normal."""
    d = uv[1] - uv[0]
    length = jnp.sqrt(jnp.sum(d * d) + 1e-12)
    ok = length > 1e-3
    along = jnp.where(ok, d / length, jnp.array([1.0, 0.0], d.dtype))
    return along, jnp.stack([-along[1], along[0]])


def beyond_region(regions: Regions, uv, width, density: int = 1) -> Points:
    """The limb's continuation just past the child joint (`beyond` widths, starting half a
    width out): it should not look like the limb, or the hypothesis is too short."""
    along, _ = _direction(uv)
    start = uv[1] + 0.5 * width * along
    end = start + regions.beyond * width * along
    n = max(regions.samples_along // 2, 2) * density
    return appearance.rectangle_points(
        start,
        end,
        height=regions.limb_fill * width,
        n_along=n,
        n_across=regions.samples_across * density,
    )


def template_region(regions: Regions, uv, width, density: int = 1) -> Points:
    """A square around the joint, `template_scale` limb widths on a side, compared sample
    by sample with frame 0 (a spatial template, not a histogram): around the shoulder it
    holds the torso's edge, the neck and what is behind, and pins the body in the image.
    Its layout follows the region's size, so a body nearer the camera matches a larger
    square when the widths follow depth (`region_widths`)."""
    del density  # compared point by point: the reference has the same samples
    return appearance.square_points(
        uv[0], side=regions.template_scale * width, n=regions.template_samples
    )


def edge_points(regions: Regions, uv, width):
    """Sample pairs straddling the limb's two long sides: (inner, outer) points (2, S) each,
    `edge_offset` widths either side of each side line, along the limb's middle."""
    _, normal = _direction(uv)
    d = uv[1] - uv[0]
    n = regions.samples_along
    t = 0.1 + 0.8 * (jnp.arange(n, dtype=jnp.float32) + 0.5) / n
    line = uv[0][None, :] + t[:, None] * d[None, :]
    e = regions.edge_offset * width
    inner, outer = [], []
    for side in (-1.0, 1.0):
        edge = line + side * 0.5 * width * normal
        inner.append(edge - side * e * normal)
        outer.append(edge + side * e * normal)
    inner, outer = jnp.concatenate(inner), jnp.concatenate(outer)
    return inner, outer


# Region samplers by kind: (regions, (n, 2) projections of the term's joints, the limb's
# apparent width px, density) -> sample points (xs, ys, kernel weights). "edges" samples
# pairs of points across a limb's sides instead (`edge_points`); a prior samples nothing.
SAMPLERS = {
    "patch": patch_region,
    "limb": limb_region,
    "disc": disc_region,
    "beyond": beyond_region,
    "template": template_region,
    "foreground": limb_region,  # the limb's rectangle, compared with the background plate
}
sampled = ("histogram", "template", "plate")
assert {k for k, v in REGION_KINDS.items() if v.compare in sampled} == set(SAMPLERS)


@jax.jit
def project_pose(cameras: Camera, pose: Float[Array, "joints 3"]):
    """Every joint's pixel position (V, J, 2) in every view, and whether it is visible."""
    return jax.vmap(lambda cam: jax.vmap(project, (None, 0))(cam, pose))(cameras)


def view_sizes(cameras: Camera) -> Float[Array, "views 2"]:
    """(width, height) of every view."""
    return jnp.stack([cameras.width, cameras.height], axis=-1)


def depths(cameras: Camera, pose: Float[Array, "joints 3"]) -> Float[Array, "views joints"]:
    """Each joint's depth along each view's optical axis, mm."""
    return jnp.einsum("vj,pj->vp", cameras.R[:, 2], pose) + cameras.t[:, 2][:, None]


def region_widths(
    regions: Regions,
    terms: tuple[Term, ...],
    cameras: Camera,
    pose: Float[Array, "3 3"],
    geometry: Geometry | None,
) -> Float[Array, "views terms"]:
    """The limb width (px) that sizes each term's region in each view: the seed's ArmHeight
    without a geometry; else the frame-0 width, times z0 / z of the region's joints (a limb
    nearer the camera looks wider) with several views and `Regions.follow_depth`."""
    num_views = cameras.R.shape[0]
    if geometry is None:
        return jnp.full((num_views, len(terms)), regions.arm_width, jnp.float32)
    follow = num_views > 1 and regions.follow_depth
    z = depths(cameras, pose) if follow else None
    cols = []
    for t in terms:
        w = geometry.widths[:, limb_of(t)]
        if z is not None:
            j = np.asarray(t.joints)
            z0 = jnp.mean(geometry.depths0[:, j], axis=1)
            w = w * z0 / jnp.maximum(jnp.mean(z[:, j], axis=1), 1.0)
        cols.append(w)
    return jnp.stack(cols, axis=1)


# This, `edge_pairs` and `project_pose` are jitted so that each is traced once per distinct
# argument, not at every call site of the chunk program (a quarter of the first call's
# tracing: docs/records/2026-12-16-cost-and-first-call-history.md); XLA inlines the calls.
@partial(jax.jit, static_argnums=(0, 1, 4))
def region_points(regions: Regions, term: Term, uv, widths, density: int) -> Points:
    """A term's region in every view: (V, S) sample xs, ys and kernel weights, from the
    views' (V, J, 2) joint projections and the region's (V,) widths."""
    joints = np.asarray(term.joints)
    sampler = SAMPLERS[term.region]
    return jax.vmap(lambda p, w: sampler(regions, p[joints], w, density))(uv, widths)


@partial(jax.jit, static_argnums=(0, 1))
def edge_pairs(regions: Regions, term: Term, uv, widths):
    """An edges term's (inner, outer) sample pairs in every view, (V, 2S, 2) each."""
    joints = np.asarray(term.joints)
    return jax.vmap(lambda p, w: edge_points(regions, p[joints], w))(uv, widths)


def sample_regions(
    regions: Regions,
    terms: tuple[Term, ...],
    uv: Float[Array, "views joints 2"],
    widths: Float[Array, "views terms"],
    density: int,
):
    """The view of each region (T*V,) and its samples (T*V, S), padded to one count.
    Regions are ordered term-major: region t*V + v is term t in view v."""
    num_views = uv.shape[0]
    per_term = [region_points(regions, t, uv, widths[:, i], density) for i, t in enumerate(terms)]
    most = max(pts[0].shape[-1] for pts in per_term)
    xs, ys, ws = [], [], []
    for px, py, pw in per_term:
        pad = most - px.shape[-1]
        # Zero-weight padding at the region's first sample: the histogram is unchanged.
        xs.append(jnp.concatenate([px, jnp.repeat(px[:, :1], pad, axis=1)], axis=1))
        ys.append(jnp.concatenate([py, jnp.repeat(py[:, :1], pad, axis=1)], axis=1))
        ws.append(jnp.concatenate([pw, jnp.zeros((num_views, pad), pw.dtype)], axis=1))
    views = np.tile(np.arange(num_views, dtype=np.int32), len(terms))
    stack = lambda a: jnp.stack(a).reshape(len(terms) * num_views, most)  # noqa: E731
    return jnp.asarray(views), stack(xs), stack(ys), stack(ws)


def measure_widths(
    regions: Regions,
    histogram: Histogram,
    frames: UInt32[Array, "views height width"],
    cameras: Camera,
    pose: Float[Array, "3 3"],
    bones_mm: Float[Array, " 2"],
) -> Float[Array, "views 2"]:
    """Each limb's apparent width (px) in each view at frame 0, read off the image.

    Thin strips parallel to the limb's axis are compared (Bhattacharyya) with the strip on
    the axis; the width is twice the first offset whose strips no longer look like the axis.
    The result is kept within [0.6, 1.6] of an anthropometric prior (a third of the bone's
    length, at the limb's depth), which it falls back to where the limb is too short in the
    image to measure.
    """
    offsets = np.arange(0, 41, dtype=np.float32)  # px from the axis (0: the axis itself)
    offsets[0] = 0.5
    uv, _ = project_pose(cameras, pose)
    z = depths(cameras, pose)
    sizes = view_sizes(cameras)
    n_along = regions.samples_along * REFERENCE_DENSITY
    num_views = uv.shape[0]

    def strips(a, b):
        """(offsets, 2 n_along) points of the strip pairs either side of the axis a -> b."""
        _, normal = _direction(jnp.stack([a, b]))
        t = (jnp.arange(n_along, dtype=jnp.float32) + 0.5) / n_along
        line = a[None, :] + t[:, None] * (b - a)[None, :]  # (n_along, 2)
        side = jnp.concatenate([-jnp.ones(n_along), jnp.ones(n_along)])
        pts = jnp.concatenate([line, line])[None] + (
            offsets[:, None, None] * side[None, :, None] * normal[None, None, :]
        )
        return pts[..., 0], pts[..., 1]

    # Every strip of both limbs in every view as one batch of regions: one gather, one
    # scatter (region (limb, view, offset)).
    xs, ys = jax.vmap(jax.vmap(strips))(uv[:, :2], uv[:, 1:])  # (V, 2, offsets, S)
    xs = jnp.swapaxes(xs, 0, 1).reshape(-1, 2 * n_along)
    ys = jnp.swapaxes(ys, 0, 1).reshape(-1, 2 * n_along)
    views = np.tile(np.repeat(np.arange(num_views, dtype=np.int32), len(offsets)), 2)
    hist = appearance.region_histograms(
        frames,
        sizes,
        jnp.asarray(views),
        xs,
        ys,
        jnp.ones_like(xs),
        bins=histogram.bins,
        interpolation="nearest",
    ).reshape(2, num_views, len(offsets), -1)
    sims = appearance.bhattacharyya(hist[:, :, 1:], hist[:, :, :1])  # (2, V, offsets - 1)
    below = sims < regions.width_edge
    measured = jnp.where(
        jnp.any(below, -1), 2.0 * jnp.asarray(offsets[1:])[jnp.argmax(below, -1)], 0.0
    )
    out = []
    for limb in (0, 1):
        a, b = uv[:, limb], uv[:, limb + 1]
        at = jnp.maximum(0.5 * (z[:, limb] + z[:, limb + 1]), 1.0)
        prior = bones_mm[limb] / 3.0 * cameras.K[:, 0, 0] / at
        length = jnp.linalg.norm(b - a, axis=-1)
        ok = (measured[limb] > 0) & (length > 2.0 * prior)
        out.append(jnp.where(ok, jnp.clip(measured[limb], 0.6 * prior, 1.6 * prior), prior))
    return jnp.stack(out, axis=1)
