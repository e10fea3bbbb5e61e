"""The likelihood as a fold over the table of terms (`Settings.terms`).

A term samples one region of every view (a sampler of `REGIONS`, drawn from the projections
of the term's joints), takes its colour histogram and compares it with a reference histogram
from frame 0 (Bhattacharyya). Every region of a hypothesis, across terms and views, is
sampled and histogrammed in one batched call (`appearance.region_histograms`). The HJM
filter's per-joint factor and the naive filter's whole-arm likelihood fold the same
per-term scores; normaliser and similarity are derived from the table.

Written for one hypothesis (one arm pose); the model `vmap`s it over particles.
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
from hjm_jax.joints import Chain
from hjm_jax.settings import REGION_JOINTS, Settings, Term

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


def patch_region(settings: Settings, uv, width, density: int = 1) -> Points:
    """The seed's square around a joint's projection (fixed size, px)."""
    del width
    return appearance.square_points(
        uv[0], side=settings.patch_size, n=settings.patch_samples * density
    )


def limb_region(settings: Settings, uv, width, density: int = 1) -> Points:
    """The limb rectangle from the parent's projection to the child's, `limb_fill` of the
    limb's width (the seed: ArmHeight)."""
    return appearance.rectangle_points(
        uv[0],
        uv[1],
        height=settings.limb_fill * width,
        n_along=settings.samples_along * density,
        n_across=settings.samples_across * density,
    )


def disc_region(settings: Settings, uv, width, density: int = 1) -> Points:
    """A disc around the joint's projection, `disc_scale` of its limb's width in radius: the
    hand at the wrist, the elbow's junction at the elbow. Pins where the limb ends."""
    radius = settings.disc_scale * width
    xs, ys, w = appearance.square_points(
        uv[0], side=2.0 * radius, n=settings.patch_samples * density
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


def beyond_region(settings: Settings, uv, width, density: int = 1) -> Points:
    """The limb's continuation just past the child joint (`beyond` widths, starting half a
    width out): it should not look like the limb, or the hypothesis is too short."""
    along, _ = _direction(uv)
    start = uv[1] + 0.5 * width * along
    end = start + settings.beyond * width * along
    n = max(settings.samples_along // 2, 2) * density
    return appearance.rectangle_points(
        start,
        end,
        height=settings.limb_fill * width,
        n_along=n,
        n_across=settings.samples_across * density,
    )


def template_region(settings: Settings, uv, width, density: int = 1) -> Points:
    """A square around the joint, `template_scale` limb widths on a side, compared sample
    by sample with frame 0 (a spatial template, not a histogram): around the shoulder it
    holds the torso's edge, the neck and what is behind, and pins the body in the image.
    Its layout follows the region's size, so a body nearer the camera matches a larger
    square when the widths follow depth (`region_widths`)."""
    del density  # compared point by point: the reference has the same samples
    return appearance.square_points(
        uv[0], side=settings.template_scale * width, n=settings.template_samples
    )


def edge_points(settings: Settings, uv, width):
    """Sample pairs straddling the limb's two long sides: (inner, outer) points (2, S) each,
    `edge_offset` widths either side of each side line, along the limb's middle."""
    _, normal = _direction(uv)
    d = uv[1] - uv[0]
    n = settings.samples_along
    t = 0.1 + 0.8 * (jnp.arange(n, dtype=jnp.float32) + 0.5) / n
    line = uv[0][None, :] + t[:, None] * d[None, :]
    e = settings.edge_offset * width
    inner, outer = [], []
    for side in (-1.0, 1.0):
        edge = line + side * 0.5 * width * normal
        inner.append(edge - side * e * normal)
        outer.append(edge + side * e * normal)
    inner, outer = jnp.concatenate(inner), jnp.concatenate(outer)
    return inner, outer


# Region samplers by name: (settings, (n, 2) projections of the term's joints, the limb's
# apparent width px, density) -> sample points (xs, ys, kernel weights).
REGIONS = {
    "patch": patch_region,
    "limb": limb_region,
    "disc": disc_region,
    "beyond": beyond_region,
    "template": template_region,
    "edges": None,  # scored by `edge_scores`, not sampled into a region
}
TEMPLATES = ("template",)  # compared sample by sample, not by histogram
EDGES = ("edges",)  # colour contrast across the limb's sides: no reference
HISTOGRAM_REGIONS = tuple(r for r in REGIONS if r not in TEMPLATES + EDGES)


def edge_scores(settings, frames, cameras, terms, pose, geometry):
    """(T, V) mean colour contrast across each limb's long sides, in [0, 1]: the distance
    between the colours just inside and just outside each side, over the largest possible
    (255 sqrt 3). A limb whose outline is in the image has edges there."""
    uv, visible = project_pose(cameras, pose)
    widths = region_widths(settings, terms, cameras, pose, geometry)
    sizes = view_sizes(cameras)
    num_views = uv.shape[0]
    out = []
    for i, t in enumerate(terms):
        inner, outer = _edge_pairs(settings, t, uv, widths[:, i])
        pts = jnp.concatenate([inner, outer], axis=1)  # (V, 2S, 2)
        views = jnp.arange(num_views, dtype=jnp.int32)
        colours, inside = appearance.region_colours(
            frames, sizes, views, pts[..., 0], pts[..., 1], "nearest"
        )
        half = inner.shape[1]
        diff = jnp.linalg.norm(colours[:, :half] - colours[:, half:], axis=-1) / (255.0 * 3**0.5)
        ok = (inside[:, :half] & inside[:, half:]).astype(jnp.float32)
        score = jnp.sum(diff * ok, -1) / jnp.maximum(jnp.sum(ok, -1), 1.0)
        seen = jnp.all(visible[:, np.asarray(t.joints)], axis=1)
        out.append(jnp.where(seen, score, 0.0))
    return jnp.stack(out)


def flexion_prior(settings: Settings, pose: Float[Array, "3 3"]) -> Float[Array, ""]:
    """Joint limits: how far (radians) the elbow flexes past the human range, 0 within it.
    The forearm can never fold back through the upper arm."""
    upper, fore = pose[1] - pose[0], pose[2] - pose[1]
    cos = jnp.sum(upper * fore) / jnp.sqrt(jnp.sum(upper**2) * jnp.sum(fore**2) + 1e-9)
    flexion = jnp.arccos(jnp.clip(cos, -1.0 + 1e-6, 1.0 - 1e-6))
    return jax.nn.relu(flexion - jnp.deg2rad(settings.max_flexion))


# Priors by name: (settings, arm pose) -> a penalty, no image.
PRIORS = {"flexion": flexion_prior}
assert (REGIONS.keys() | PRIORS.keys()) == REGION_JOINTS.keys()


class Table(NamedTuple):
    """The active terms of a chain, and which reference each one compares with (static)."""

    terms: tuple[Term, ...]
    references: tuple[Term, ...]  # the distinct reference regions, sampled at frame 0
    reference_of: tuple[int, ...]  # per term, its index in `references`

    def of_factor(self, arm_joint: int) -> tuple[int, ...]:
        """Indices of the terms in the HJM factor of `arm_joint`."""
        return tuple(i for i, t in enumerate(self.terms) if arm_joint in t.factors)


def term_table(settings: Settings, chain: Chain) -> Table:
    """The terms that enter some tracked joint's factor (a term of a fixed shoulder only
    scores a constant and is left out), with their references."""
    by_name = {t.name: t for t in settings.terms}
    terms = tuple(t for t in settings.terms if set(t.factors) & set(chain.tracked) and t.weight > 0)
    references: list[Term] = []
    reference_of = []
    for t in terms:
        ref = by_name[t.reference] if t.reference else t
        if ref not in references:
            references.append(ref)
        reference_of.append(references.index(ref))
    return Table(terms, tuple(references), tuple(reference_of))


# This, `_edge_pairs` and `project_pose` are jitted so that each is traced once per distinct
# argument: the chunk program calls them from every factor, the references and the drift,
# and tracing them anew at each site was a quarter of the first call's tracing time
# (README, Benchmarks). The compiled programs do the same (XLA inlines the calls; the
# tracks are bit for bit the same).
@partial(jax.jit, static_argnums=(0, 1, 4))
def _region_points(settings: Settings, term: Term, uv, widths, density: int) -> Points:
    """A term's region in every view: (V, S) sample xs, ys and kernel weights, from the
    views' (V, J, 2) joint projections and the region's (V,) widths."""
    joints = np.asarray(term.joints)
    sampler = REGIONS[term.region]
    return jax.vmap(lambda p, w: sampler(settings, p[joints], w, density))(uv, widths)


@partial(jax.jit, static_argnums=(0, 1))
def _edge_pairs(settings: Settings, term: Term, uv, widths):
    """An edges term's (inner, outer) sample pairs in every view, (V, 2S, 2) each."""
    joints = np.asarray(term.joints)
    return jax.vmap(lambda p, w: edge_points(settings, p[joints], w))(uv, widths)


def _sample(
    settings: Settings,
    terms: tuple[Term, ...],
    uv: Float[Array, "views joints 2"],
    widths: Float[Array, "views terms"],
    density: int,
):
    """The view of each region (T*V,) and its samples (T*V, S), padded to one count.
    Regions are ordered term-major: region t*V + v is term t in view v."""
    num_views = uv.shape[0]
    per_term = [_region_points(settings, t, uv, widths[:, i], density) for i, t in enumerate(terms)]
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
    settings: Settings,
    terms: tuple[Term, ...],
    cameras: Camera,
    pose: Float[Array, "3 3"],
    geometry: Geometry | None,
) -> Float[Array, "views terms"]:
    """The limb width (px) that sizes each term's region in each view: the seed's ArmHeight
    without a geometry; else the frame-0 width, times z0 / z of the region's joints (a limb
    nearer the camera looks wider) with several views and `width_with_depth_views`."""
    num_views = cameras.R.shape[0]
    if geometry is None:
        return jnp.full((num_views, len(terms)), settings.arm_height, jnp.float32)
    follow = num_views > 1 and settings.width_with_depth_views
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


def _histograms(settings, frames, cameras, terms, pose, density, geometry, kind=None):
    """(T, V, cells) histograms of the terms' regions for one arm pose, and (T, V)
    visibility (every joint of the region in front of the camera)."""
    uv, visible = project_pose(cameras, pose)
    kind = kind or settings.histogram
    widths = region_widths(settings, terms, cameras, pose, geometry)
    views, xs, ys, ws = _sample(settings, terms, uv, widths, density)
    sizes = view_sizes(cameras)
    seen = jnp.stack([jnp.all(visible[:, np.asarray(t.joints)], axis=1) for t in terms])
    shape = (len(terms), uv.shape[0], -1)
    hist = _region_histograms(settings, frames, sizes, views, xs, ys, ws, kind)
    return hist.reshape(shape), seen


def _region_histograms(settings, frames, sizes, views, xs, ys, ws, kind):
    return appearance.region_histograms(
        frames,
        sizes,
        views,
        xs,
        ys,
        ws,
        bins=settings.bins,
        kind=kind,
        bandwidth=settings.bandwidth,
        interpolation="bilinear" if kind == "soft" else settings.interpolation,
    )


def template_samples(settings: Settings, table: Table) -> int:
    """Samples per template reference (1 when the table has no template)."""
    has = any(t.region in TEMPLATES for t in table.references)
    return settings.template_samples**2 if has else 1


def reference_templates(
    settings: Settings,
    table: Table,
    frames: UInt32[Array, "views height width"],
    cameras: Camera,
    pose: Float[Array, "3 3"],
    geometry: Geometry | None = None,
) -> Float[Array, "views references samples 3"]:
    """Frame 0's colours at the samples of each template reference (zeros for the rest):
    (V, R, S, 4), the last channel 1 where the sample was inside the view."""
    num_views = cameras.R.shape[0]
    size = template_samples(settings, table)
    rows = [jnp.zeros((num_views, size, 4), jnp.float32)] * len(table.references)
    for k, t in enumerate(table.references):
        if t.region in TEMPLATES:
            colours, inside = _template_colours(settings, frames, cameras, (t,), pose, geometry)
            rows[k] = jnp.concatenate([colours[0], inside[0][..., None]], axis=-1)
    return jnp.stack(rows, axis=1)


def _template_colours(settings, frames, cameras, terms, pose, geometry):
    """(T, V, S, 3) colours at the terms' template samples and (T, V, S) inside masks."""
    uv, _ = project_pose(cameras, pose)
    widths = region_widths(settings, terms, cameras, pose, geometry)
    views, xs, ys, _ = _sample(settings, terms, uv, widths, 1)
    sizes = view_sizes(cameras)
    colours, inside = appearance.region_colours(frames, sizes, views, xs, ys)
    shape = (len(terms), uv.shape[0], xs.shape[-1])
    return colours.reshape(*shape, 3), inside.reshape(shape).astype(jnp.float32)


def template_kernel(settings: Settings) -> Float[Array, " samples"]:
    """The template's sample weights (the square's kernel)."""
    return appearance.square_points(jnp.zeros(2), side=1.0, n=settings.template_samples)[2]


def template_similarity(
    settings: Settings,
    colours: Float[Array, "... samples 3"],
    inside: Float[Array, "... samples"],
    reference: Float[Array, "... samples 4"],
    weights: Float[Array, " samples"],
) -> Float[Array, "..."]:
    """Mean over samples seen now and at frame 0 of exp(-|c - c0|^2 / (2 sigma^2)), kernel-
    weighted; 0 when no sample is seen in both."""
    d2 = jnp.sum((colours - reference[..., :3]) ** 2, axis=-1)
    k = weights * inside * reference[..., 3]
    match = jnp.exp(-0.5 * d2 / (settings.template_sigma**2))
    total = jnp.sum(k, axis=-1)
    return jnp.sum(k * match, axis=-1) / jnp.where(total > 0, total, 1.0)


def reference_histograms(
    settings: Settings,
    table: Table,
    frames: UInt32[Array, "views height width"],
    cameras: Camera,
    pose: Float[Array, "3 3"],
    geometry: Geometry | None = None,
) -> Float[Array, "views references cells"]:
    """Reference histograms of the table's reference regions in every view, from frame 0
    and its given pose, sampled `REFERENCE_DENSITY` times more densely. (A prior's row is
    unused.)"""
    num_views = cameras.R.shape[0]
    rows = [jnp.zeros((num_views, settings.num_bins), jnp.float32)] * len(table.references)
    image = [k for k, t in enumerate(table.references) if t.region in HISTOGRAM_REGIONS]
    if image:
        refs = tuple(table.references[k] for k in image)
        hist, _ = _histograms(settings, frames, cameras, refs, pose, REFERENCE_DENSITY, geometry)

        for n, k in enumerate(image):
            rows[k] = hist[n]
    return jnp.stack(rows, axis=1)


def measure_widths(
    settings: Settings,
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
    n_along = settings.samples_along * REFERENCE_DENSITY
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
        bins=settings.bins,
        interpolation="nearest",
    ).reshape(2, num_views, len(offsets), -1)
    sims = appearance.bhattacharyya(hist[:, :, 1:], hist[:, :, :1])  # (2, V, offsets - 1)
    below = sims < settings.width_edge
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


def term_scores(
    settings: Settings,
    table: Table,
    which: tuple[int, ...],
    frames: UInt32[Array, "views height width"],
    cameras: Camera,
    references: Float[Array, "views references cells"],
    view_weights: Float[Array, " views"],
    pose: Float[Array, "3 3"],
    *rest,
    **named,
) -> Float[Array, " terms"]:
    """Per term of `which`: the view-weighted sum of its similarities (0 in a view where the
    region's joints are not visible), or a prior's penalty, for one arm pose; the other
    arguments as `view_scores`' (kind, geometry, template references)."""
    per_view = view_scores(
        settings, table, which, frames, cameras, references, pose, *rest, **named
    )
    return reduce_views(tuple(table.terms[i] for i in which), per_view, view_weights)


def view_scores(
    settings: Settings,
    table: Table,
    which: tuple[int, ...],
    frames: UInt32[Array, "views height width"],
    cameras: Camera,
    references: Float[Array, "views references cells"],
    pose: Float[Array, "3 3"],
    kind: str | None = None,
    geometry: Geometry | None = None,
    template_references: Float[Array, "views references samples 4"] | None = None,
) -> Float[Array, "terms views"]:
    """Per term of `which` and view: its similarity there (0 where the region's joints are not
    visible); a prior's penalty, which no view sees, in every column."""
    histogram = [i for i in which if table.terms[i].region in HISTOGRAM_REGIONS]
    image = histogram
    templates = [i for i in which if table.terms[i].region in TEMPLATES]
    edges = [i for i in which if table.terms[i].region in EDGES]
    num_views = cameras.R.shape[0]
    out = {}
    if edges:
        terms = tuple(table.terms[i] for i in edges)
        sim = edge_scores(settings, frames, cameras, terms, pose, geometry)
        out.update(zip(edges, sim, strict=True))
    if templates:
        terms = tuple(table.terms[i] for i in templates)
        colours, inside = _template_colours(settings, frames, cameras, terms, pose, geometry)
        refs = jnp.swapaxes(
            template_references[:, np.asarray([table.reference_of[i] for i in templates])], 0, 1
        )
        sim = template_similarity(settings, colours, inside, refs, template_kernel(settings))
        out.update(zip(templates, sim, strict=True))
    if image:
        terms = tuple(table.terms[i] for i in image)
        hist, seen = _histograms(settings, frames, cameras, terms, pose, 1, geometry, kind)
        refs = jnp.swapaxes(references[:, np.asarray([table.reference_of[i] for i in image])], 0, 1)
        sim = jnp.where(seen, appearance.bhattacharyya(hist, refs), 0.0)
        out.update(zip(image, sim, strict=True))
    for i in which:
        if i not in out:
            prior = PRIORS[table.terms[i].region](settings, pose)
            out[i] = jnp.broadcast_to(prior, (num_views,))
    return jnp.stack([out[i] for i in which])


def reduce_views(
    terms: tuple[Term, ...],
    scores: Float[Array, "... terms views"],
    view_weights: Float[Array, " views"] | Float[Array, "terms views"],
) -> Float[Array, "... terms"]:
    """Per term, the view-weighted sum of its per-view scores (`view_scores`); a prior's
    penalty once, whatever the views' weights."""
    weights = jnp.broadcast_to(view_weights, (len(terms), scores.shape[-1]))
    summed = jnp.sum(scores * weights, axis=-1)
    prior = np.asarray([t.region in PRIORS for t in terms])
    return jnp.where(prior, scores[..., 0], summed) if prior.any() else summed


# Regions drawn along a limb: a view that sees the limb end-on sees little of them.
ALONG_LIMB = ("limb", "beyond", "edges")


def view_visibility(
    settings: Settings,
    terms: tuple[Term, ...],
    cameras: Camera,
    pose: Float[Array, "3 3"],
    geometry: Geometry,
    bones: Float[Array, " 2"],
) -> Float[Array, "terms views"]:
    """How well each view sees each term's region at `pose`, in [0, 1]: 0 where one of the
    region's joints is behind the camera; else the share of the region inside the image,
    times, for a region along a limb, the limb's projected length over its length seen
    side-on at its depth (an end-on limb is a blob that any hypothesis matches). A prior
    is seen everywhere (1)."""
    uv, visible = project_pose(cameras, pose)
    z = depths(cameras, pose)
    sizes = view_sizes(cameras)
    widths = region_widths(settings, terms, cameras, pose, geometry)
    rows = []
    for i, t in enumerate(terms):
        if t.region in PRIORS:
            rows.append(jnp.ones(uv.shape[0], jnp.float32))
            continue
        joints = np.asarray(t.joints)
        if t.region in EDGES:
            pts = jnp.concatenate(_edge_pairs(settings, t, uv, widths[:, i]), axis=1)
            xs, ys, ws = pts[..., 0], pts[..., 1], jnp.ones(pts.shape[:2], jnp.float32)
        else:
            xs, ys, ws = _region_points(settings, t, uv, widths[:, i], 1)
        inside = appearance.in_view(sizes[:, None, :], xs, ys)
        share = jnp.sum(jnp.where(inside, ws, 0.0), -1) / jnp.maximum(jnp.sum(ws, -1), 1e-6)
        if t.region in ALONG_LIMB:
            a, b = t.joints[0], t.joints[1]
            seen_px = jnp.linalg.norm(uv[:, b] - uv[:, a], axis=-1)
            at = jnp.maximum(0.5 * (z[:, a] + z[:, b]), 1.0)
            side_on = bones[limb_of(t)] * cameras.K[:, 0, 0] / at
            share = share * jnp.clip(seen_px / jnp.maximum(side_on, 1e-6), 0.0, 1.0)
        rows.append(jnp.where(jnp.all(visible[:, joints], axis=1), share, 0.0))
    return jnp.stack(rows)


def share_views(
    view_weights: Float[Array, " views"], seen: Float[Array, "terms views"]
) -> Float[Array, "terms views"]:
    """Per term, the sequence's view weights scaled by `seen` and rescaled to their total:
    the likelihood's temperature stays, the views that see the term carry it. A term no view
    sees keeps the sequence's weights (its score is the same for every hypothesis). One view
    keeps its weight exactly."""
    if view_weights.shape[0] == 1:
        return jnp.broadcast_to(view_weights, seen.shape)
    scaled = view_weights[None, :] * seen
    total = jnp.sum(scaled, axis=-1, keepdims=True)
    ok = total > 1e-6
    shared = scaled * (jnp.sum(view_weights) / jnp.where(ok, total, 1.0))
    return jnp.where(ok, shared, jnp.broadcast_to(view_weights, seen.shape))


def fold(
    terms: tuple[Term, ...],
    scores: Float[Array, "... terms"],
    view_weights: Float[Array, " views"] | Float[Array, "terms views"],
    scale: Float[Array, ""],
) -> tuple[Float[Array, "..."], Float[Array, "..."]]:
    """(log-likelihood, similarity) of per-term scores (`reduce_views`).

    log p(z | x) = -scale * (sum_sim w (V_w - s) + sum_pen w s), V_w the term's views' total
    weight; the similarity is the weighted mean over the similarity terms (0 without any).
    `view_weights` is one weight per view, or per term and view.
    """
    totals = jnp.sum(jnp.broadcast_to(view_weights, (len(terms), view_weights.shape[-1])), -1)
    # Summed term by term, in table order: a few terms, and a fixed order of rounding.
    total = cost = jnp.zeros(scores.shape[:-1], scores.dtype)
    norm = jnp.zeros((), scores.dtype)
    for i, t in enumerate(terms):
        if t.kind == "similarity":
            total = total + t.weight * scores[..., i]
            norm = norm + t.weight * totals[i]
        else:
            cost = cost + t.weight * scores[..., i]
    cost = (norm - total) + cost
    return -scale * cost, total / jnp.where(norm > 0, norm, 1.0)
