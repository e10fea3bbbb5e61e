"""The likelihood as a fold over the table of terms (`Likelihood.terms`).

Each term is scored by its region kind's comparison (`REGION_KINDS[...].compare`): a
histogram against a reference histogram (Bhattacharyya), a spatial template against frame
0's colours, the colour contrast across a limb's sides, a prior on the pose, or a joint's
2D detections (a robust log density, `keypoint_density`). Every
histogram region of a hypothesis, across terms and views, is sampled and histogrammed in one
batched call. The HJM filter's per-joint factor and the naive filter's whole-arm likelihood
fold the same per-term scores; normaliser and similarity are derived from the table.

Written for one hypothesis (one arm pose); the model `vmap`s it over particles.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, UInt32

from hjm_jax.arm import appearance, seeding
from hjm_jax.arm.projection import project
from hjm_jax.arm.regions import (
    Geometry,
    edge_pairs,
    project_pose,
    region_widths,
    sample_regions,
    view_sizes,
)
from hjm_jax.data.calibration import Camera
from hjm_jax.joints import Chain
from hjm_jax.settings import COMPARES, REGION_KINDS, Histogram, Likelihood, Regions, Term


class Table(NamedTuple):
    """The active terms of a chain, and which reference each one compares with (static)."""

    terms: tuple[Term, ...]
    references: tuple[Term, ...]  # the distinct reference regions, sampled at frame 0
    reference_of: tuple[int, ...]  # per term, its index in `references`

    @property
    def scores_keypoints(self) -> bool:
        """Whether the table has keypoint terms (the sequence has keypoints, and they weigh)."""
        return any(t.kind == "density" for t in self.terms)

    def of_factor(self, arm_joint: int) -> tuple[int, ...]:
        """Indices of the terms in the HJM factor of `arm_joint`."""
        return tuple(i for i, t in enumerate(self.terms) if arm_joint in t.factors)


def term_table(
    terms: tuple[Term, ...], chain: Chain, keypoints: bool = False, views: int = 1
) -> Table:
    """The terms that enter some tracked joint's factor (a term of a fixed shoulder only
    scores a constant and is left out), with their references; keypoint terms only when
    the sequence has `keypoints`, and only the terms whose `max_views` admits `views`."""
    by_name = {t.name: t for t in terms}
    terms = tuple(
        t
        for t in terms
        if set(t.factors) & set(chain.tracked)
        and t.weight > 0
        and (keypoints or REGION_KINDS[t.region].compare != "keypoint")
        and (t.max_views == 0 or views <= t.max_views)
    )
    references: list[Term] = []
    reference_of = []
    for t in terms:
        ref = by_name[t.reference] if t.reference else t
        if ref not in references:
            references.append(ref)
        reference_of.append(references.index(ref))
    return Table(terms, tuple(references), tuple(reference_of))


def sampled_regions(regions: Regions, cameras: Camera, terms, pose, geometry, density: int = 1):
    """Every term's region in every view for one arm pose: (V, J) which joints are in front
    of each camera, each region's view, samples and weights (`sample_regions`), the views'
    sizes, and (T, V) which regions have all their joints in front."""
    uv, visible = project_pose(cameras, pose)
    widths = region_widths(regions, terms, cameras, pose, geometry)
    views, xs, ys, ws = sample_regions(regions, terms, uv, widths, density)
    seen = jnp.stack([jnp.all(visible[:, np.asarray(t.joints)], axis=1) for t in terms])
    return views, xs, ys, ws, view_sizes(cameras), seen


def histograms(
    regions: Regions,
    histogram: Histogram,
    frames,
    cameras: Camera,
    terms: tuple[Term, ...],
    pose,
    density: int,
    geometry: Geometry | None,
    kind: str | None = None,
):
    """(T, V, cells) histograms of the terms' regions for one arm pose, and (T, V)
    visibility (every joint of the region in front of the camera); `kind` overrides
    `histogram.kind` ("soft" for gradients, always sampled bilinearly)."""
    kind = kind or histogram.kind
    views, xs, ys, ws, sizes, seen = sampled_regions(
        regions, cameras, terms, pose, geometry, density
    )
    hist = appearance.region_histograms(
        frames,
        sizes,
        views,
        xs,
        ys,
        ws,
        bins=histogram.bins,
        kind=kind,
        bandwidth=histogram.bandwidth,
        interpolation="bilinear" if kind == "soft" else histogram.interpolation,
    )
    return hist.reshape(len(terms), seen.shape[1], -1), seen


def template_colours(regions, frames, cameras, terms, pose, geometry):
    """(T, V, S, 3) colours at the terms' template samples and (T, V, S) inside masks."""
    views, xs, ys, _, sizes, seen = sampled_regions(regions, cameras, terms, pose, geometry)
    colours, inside = appearance.region_colours(frames, sizes, views, xs, ys)
    shape = (len(terms), seen.shape[1], xs.shape[-1])
    return colours.reshape(*shape, 3), inside.reshape(shape).astype(jnp.float32)


def plate_scores(likelihood, regions, evidence, terms, pose):
    """(T, V) per term and view, how unlike the view's background plate the region's samples
    are: each sample's colour distance from the plate (a share of the RGB cube's diagonal)
    over `plate_contrast`, capped at 1, averaged with the sampler's weights over the samples
    inside the view; 0 where a joint is behind the camera or the view has no plate."""
    ev = evidence
    views, xs, ys, ws, sizes, seen = sampled_regions(regions, ev.cameras, terms, pose, ev.geometry)
    now, inside = appearance.region_colours(ev.frames, sizes, views, xs, ys)
    plate, _ = appearance.region_colours(ev.plates, sizes, views, xs, ys)
    distance = jnp.linalg.norm(now - plate, axis=-1) / (255.0 * 3**0.5)
    unlike = jnp.minimum(distance / likelihood.plate_contrast, 1.0)
    w = ws * inside.astype(jnp.float32)
    score = jnp.sum(unlike * w, -1) / jnp.maximum(jnp.sum(w, -1), 1e-6)
    score = score.reshape(seen.shape)
    return jnp.where(seen & ev.plate_ok[None, :], score, 0.0)


def template_kernel(regions: Regions) -> Float[Array, " samples"]:
    """The template's sample weights (the square's kernel)."""
    return appearance.square_points(jnp.zeros(2), side=1.0, n=regions.template_samples)[2]


def template_similarity(
    template_std: float,
    colours: Float[Array, "... samples 3"],
    inside: Float[Array, "... samples"],
    reference: Float[Array, "... samples 4"],
    weights: Float[Array, " samples"],
) -> Float[Array, "..."]:
    """Mean over samples seen now and at frame 0 of exp(-|c - c0|^2 / (2 sigma^2)), kernel-
    weighted; 0 when no sample is seen in both."""
    d2 = jnp.sum((colours - reference[..., :3]) ** 2, axis=-1)
    k = weights * inside * reference[..., 3]
    match = jnp.exp(-0.5 * d2 / (template_std**2))
    total = jnp.sum(k, axis=-1)
    return jnp.sum(k * match, axis=-1) / jnp.where(total > 0, total, 1.0)


def edge_scores(regions, frames, cameras, terms, pose, geometry):
    """(T, V) mean colour contrast across each limb's long sides, in [0, 1]: the distance
    between the colours just inside and just outside each side, over the largest possible
    (255 sqrt 3). A limb whose outline is in the image has edges there."""
    uv, visible = project_pose(cameras, pose)
    widths = region_widths(regions, terms, cameras, pose, geometry)
    sizes = view_sizes(cameras)
    num_views = uv.shape[0]
    out = []
    for i, t in enumerate(terms):
        inner, outer = edge_pairs(regions, t, uv, widths[:, i])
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


def flexion_prior(likelihood: Likelihood, pose: Float[Array, "3 3"]) -> Float[Array, ""]:
    """Joint limits: how far (radians) the elbow flexes past the human range, 0 within it.
    The forearm can never fold back through the upper arm."""
    upper, fore = pose[1] - pose[0], pose[2] - pose[1]
    cos = jnp.sum(upper * fore) / jnp.sqrt(jnp.sum(upper**2) * jnp.sum(fore**2) + 1e-9)
    flexion = jnp.arccos(jnp.clip(cos, -1.0 + 1e-6, 1.0 - 1e-6))
    return jax.nn.relu(flexion - jnp.deg2rad(likelihood.max_flexion))


# Priors by name: (likelihood settings, arm pose) -> a penalty, no image.
PRIORS = {"flexion": flexion_prior}


def keypoint_density(
    likelihood: Likelihood,
    uv: Float[Array, "views 2"],
    detections: Float[Array, "views 2 3"],
    std_px: Float[Array, " views"],
) -> Float[Array, " views"]:
    """Per view, the log density of a joint's detections at its projection `uv`, robust to
    what detectors do, 0 at a perfect hit:

        c * [log((1 - swap) g(own) + swap g(other) + outlier) - log(1 - swap + outlier)],

    g(d) = exp(-|uv - d|^2 / 2 std^2) for a detection (0 for a missed one), `own` the
    detection of this arm, `other` that of the other arm (a detector's left/right swap, of
    prior `swap`), `outlier` a floor for detections that explain nothing, and c the own
    detection's confidence: where this arm's joint is missed the view says nothing."""

    def g(d):
        d2 = jnp.sum((uv - d[:, :2]) ** 2, -1)
        return jnp.where(d[:, 2] > 0, jnp.exp(-0.5 * d2 / (std_px * std_px)), 0.0)

    swap, floor = likelihood.keypoint_swap, likelihood.keypoint_outlier
    own, other = detections[:, 0], detections[:, 1]
    dens = (1.0 - swap) * g(own) + swap * g(other)
    return own[:, 2] * (jnp.log(dens + floor) - jnp.log(1.0 - swap + floor))


def keypoint_misses(
    likelihood: Likelihood,
    density: Float[Array, "... views"],
    confidence: Float[Array, " views"],
) -> Bool[Array, "..."]:
    """Whether a joint's projection misses its detections: some view has one of at least
    `keypoint_lost_confidence` and in none of those views does `keypoint_density` (its
    `density`) rise above the outlier floor (g(own) and g(other) both fallen to it: about
    3 stds from either at the default floor)."""
    swap, floor = likelihood.keypoint_swap, likelihood.keypoint_outlier
    level = jnp.log(2.0 * floor) - jnp.log(1.0 - swap + floor)  # dens = floor, per confidence
    confident = confidence >= likelihood.keypoint_lost_confidence
    hit = confident & (density > confidence * level)
    return jnp.any(confident) & ~jnp.any(hit, axis=-1)


def keypoint_std_px(likelihood: Likelihood, cameras: Camera, geometry: Geometry, joint):
    """(V,) the keypoint detector's std in each view's pixels for an arm joint:
    `keypoint_std` mm at the joint's frame-0 depth, at least 1 px."""
    std = likelihood.keypoint_std * cameras.K[:, 0, 0] / geometry.depths0[:, joint]
    return jnp.maximum(std, 1.0)


def keypoint_scores(likelihood, cameras, terms, pose, keypoints, geometry):
    """(T, V) keypoint densities of the terms' joints (`keypoint_density`); 0 in a view
    where the joint is behind the camera. `keypoints` (V, 2, 3, 3): the person picked in
    each view (`pick_person`), this arm and the other."""
    uv, visible = project_pose(cameras, pose)
    out = []
    for t in terms:
        (j,) = t.joints
        std = keypoint_std_px(likelihood, cameras, geometry, j)
        dens = keypoint_density(likelihood, uv[:, j], keypoints[:, :, j], std)
        out.append(jnp.where(visible[:, j], dens, 0.0))
    return jnp.stack(out)


def pick_person(
    cameras: Camera,
    pose: Float[Array, "3 3"],
    keypoints: Float[Array, "views people 2 3 3"],
) -> Float[Array, "views 2 3 3"]:
    """In each view, the person whose arm (this one or, swapped, the other) lies nearest
    `pose` (the previous frame's estimate): mean pixel distance over the detected joints."""
    uv, _ = project_pose(cameras, pose)  # (V, 3, 2)
    seen = keypoints[..., 2] > 0  # (V, P, 2, 3)
    dist = jnp.linalg.norm(keypoints[..., :2] - uv[:, None, None], axis=-1)
    count = jnp.sum(seen, -1, dtype=jnp.float32)
    mean = jnp.sum(jnp.where(seen, dist, 0.0), -1) / jnp.maximum(count, 1)
    mean = jnp.where(count > 0, mean, jnp.inf)  # (V, P, 2)
    best = jnp.argmin(jnp.min(mean, -1), axis=-1)  # (V,)
    return jnp.take_along_axis(keypoints, best[:, None, None, None, None], axis=1)[:, 0]


def untangle_swaps(
    likelihood: Likelihood,
    cameras: Camera,
    geometry: Geometry,
    keypoints: Float[Array, "views 2 3 3"],
) -> Float[Array, "views 2 3 3"]:
    """With three views or more, the views' arms relabelled where a minority of them has
    the detector's left and right swapped: of every such choice of views (none included),
    the one whose arms, triangulated from each view's detections so labelled, explain them
    best, each swapped view costing its prior (`keypoint_swap`). A view's swap is then read
    off the others, not off the track, which may itself sit where two views' detections of
    different arms meet. Fewer views, or a swap prior of 0: the detections as they are."""
    num_views = keypoints.shape[0]
    choices = [c for c in itertools.product((0, 1), repeat=num_views) if 2 * sum(c) < num_views]
    if len(choices) < 2 or likelihood.keypoint_swap <= 0:
        return keypoints
    # Every (choice, arm, joint) at once: each view's slot, (C, 2, 3, V).
    c = np.asarray(choices)  # (C, V)
    shape = (len(choices), 2, 3, num_views)
    slots = np.broadcast_to(c[:, None, None, :] ^ np.arange(2)[None, :, None, None], shape)
    joint = np.broadcast_to(np.arange(3)[None, None, :, None], shape)
    view = np.broadcast_to(np.arange(num_views), shape)
    det = keypoints[view, slots, joint]  # (C, 2, 3, V, 3)
    origins, directions = jax.vmap(jax.vmap(jax.vmap(seeding.pixel_ray, (None, 0)), (None, 0)))(
        cameras, keypoints[..., :2]
    )  # (V, 2, 3, 3) each: per view, arm and joint
    o, d = origins[view, slots, joint], directions[view, slots, joint]  # (C, 2, 3, V, 3)
    w = det[..., 2]
    across = jnp.eye(3) - d[..., :, None] * d[..., None, :]  # off each ray
    a = jnp.einsum("...v,...vij->...ij", w, across) + 1e-6 * jnp.eye(3)
    b = jnp.einsum("...v,...vij,...vj->...i", w, across, o)
    point = _solve3(a, b)  # (C, 2, 3, 3): each arm's joints, triangulated
    uv, _ = jax.vmap(jax.vmap(project, (0, None)), (None, 0))(cameras, point.reshape(-1, 3))
    uv = uv.reshape(det.shape[:-1] + (2,))
    std = jnp.stack([keypoint_std_px(likelihood, cameras, geometry, j) for j in range(3)], 1)
    d2 = jnp.sum((uv - det[..., :2]) ** 2, -1) / jnp.swapaxes(std, 0, 1)[None, None] ** 2
    floor, swap = likelihood.keypoint_outlier, likelihood.keypoint_swap
    cost = w * (jnp.log1p(floor) - jnp.log(jnp.exp(-0.5 * d2) + floor))
    seen = jnp.sum(w > 0, -1, keepdims=True) >= 2  # a joint seen by one view fits anywhere
    misfit = jnp.sum(jnp.where(seen, cost, 0.0), axis=(1, 2, 3))  # (C,)
    prior = c.sum(1) * float(np.log((1.0 - swap) / swap))
    swapped = jnp.asarray(c.astype(bool))[jnp.argmin(misfit + prior)]  # (V,)
    return jnp.where(swapped[:, None, None, None], jnp.flip(keypoints, axis=1), keypoints)


def _solve3(a: Float[Array, "... 3 3"], b: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """x with a x = b for batches of 3 x 3 systems, by the adjugate (no LAPACK call)."""
    r0, r1, r2 = a[..., 0, :], a[..., 1, :], a[..., 2, :]
    adj = jnp.stack([jnp.cross(r1, r2), jnp.cross(r2, r0), jnp.cross(r0, r1)], -1)
    det = jnp.sum(r0 * jnp.cross(r1, r2), -1)
    return jnp.einsum("...ij,...j->...i", adj, b) / det[..., None]


class Scoring(NamedTuple):
    """How terms are scored (static): the settings they read and the table."""

    regions: Regions
    histogram: Histogram
    likelihood: Likelihood
    table: Table


class Evidence(NamedTuple):
    """What a frame's scores are measured against (traced): the frame's views, their
    cameras, the reference histograms (V, R, cells) and templates (V, R, S, 4) of the
    table's references, and the limbs' geometry."""

    frames: UInt32[Array, "views height width"]
    cameras: Camera
    references: Float[Array, "views references cells"]
    templates: Float[Array, "views references samples 4"]
    geometry: Geometry | None
    keypoints: Float[Array, "views 2 3 3"] | None = None  # `pick_person`'s, for keypoint terms
    plates: UInt32[Array, "views height width"] | None = None  # for "plate" terms
    plate_ok: Bool[Array, " views"] | None = None  # the views that have a plate


def term_scores(
    scoring: Scoring,
    which: tuple[int, ...],
    evidence: Evidence,
    pose: Float[Array, "3 3"],
    view_weights: Float[Array, " views"],
    kind: str | None = None,
) -> Float[Array, " terms"]:
    """Per term of `which`: the view-weighted sum of its similarities (0 in a view where the
    region's joints are not visible), or a prior's penalty, for one arm pose."""
    per_view = view_scores(scoring, which, evidence, pose, kind)
    return reduce_views(tuple(scoring.table.terms[i] for i in which), per_view, view_weights)


def view_scores(
    scoring: Scoring,
    which: tuple[int, ...],
    evidence: Evidence,
    pose: Float[Array, "3 3"],
    kind: str | None = None,
) -> Float[Array, "terms views"]:
    """Per term of `which` and view: its similarity there (0 where the region's joints are not
    visible); a prior's penalty, which no view sees, in every column. `kind` overrides the
    histogram kind ("soft" for gradients)."""
    regions, table, ev = scoring.regions, scoring.table, evidence
    by_compare = {c: [] for c in COMPARES}
    for i in which:
        by_compare[REGION_KINDS[table.terms[i].region].compare].append(i)
    num_views = ev.cameras.R.shape[0]
    out = {}
    if edges := by_compare["edges"]:
        chosen = tuple(table.terms[i] for i in edges)
        sim = edge_scores(regions, ev.frames, ev.cameras, chosen, pose, ev.geometry)
        out.update(zip(edges, sim, strict=True))
    if templates := by_compare["template"]:
        chosen = tuple(table.terms[i] for i in templates)
        colours, inside = template_colours(
            regions, ev.frames, ev.cameras, chosen, pose, ev.geometry
        )
        refs = jnp.swapaxes(
            ev.templates[:, np.asarray([table.reference_of[i] for i in templates])], 0, 1
        )
        kernel = template_kernel(regions)
        std = scoring.likelihood.template_std
        sim = template_similarity(std, colours, inside, refs, kernel)
        out.update(zip(templates, sim, strict=True))
    if image := by_compare["histogram"]:
        chosen = tuple(table.terms[i] for i in image)
        hist, seen = histograms(
            regions, scoring.histogram, ev.frames, ev.cameras, chosen, pose, 1, ev.geometry, kind
        )
        refs = jnp.swapaxes(
            ev.references[:, np.asarray([table.reference_of[i] for i in image])], 0, 1
        )
        sim = jnp.where(seen, appearance.bhattacharyya(hist, refs), 0.0)
        out.update(zip(image, sim, strict=True))
    for i in by_compare["prior"]:
        prior = PRIORS[table.terms[i].region](scoring.likelihood, pose)
        out[i] = jnp.broadcast_to(prior, (num_views,))
    if plated := by_compare["plate"]:
        chosen = tuple(table.terms[i] for i in plated)
        sim = plate_scores(scoring.likelihood, regions, ev, chosen, pose)
        out.update(zip(plated, sim, strict=True))
    if detected := by_compare["keypoint"]:
        chosen = tuple(table.terms[i] for i in detected)
        dens = keypoint_scores(
            scoring.likelihood, ev.cameras, chosen, pose, ev.keypoints, ev.geometry
        )
        out.update(zip(detected, dens, strict=True))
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
    prior = np.asarray([REGION_KINDS[t.region].compare == "prior" for t in terms])
    return jnp.where(prior, scores[..., 0], summed) if prior.any() else summed


def fold(
    terms: tuple[Term, ...],
    scores: Float[Array, "... terms"],
    view_weights: Float[Array, " views"] | Float[Array, "terms views"],
    scale: Float[Array, ""],
) -> tuple[Float[Array, "..."], Float[Array, "..."]]:
    """(log-likelihood, similarity) of per-term scores (`reduce_views`).

    log p(z | x) = -scale * (sum_sim w (V_w - s) + sum_pen w s) + sum_dens w s, V_w the term's
    views' total weight; the similarity is the weighted mean over the similarity terms (0
    without any). `view_weights` is one weight per view, or per term and view.
    """
    totals = jnp.sum(jnp.broadcast_to(view_weights, (len(terms), view_weights.shape[-1])), -1)
    # Summed term by term, in table order: a few terms, and a fixed order of rounding.
    total = cost = jnp.zeros(scores.shape[:-1], scores.dtype)
    norm = jnp.zeros((), scores.dtype)
    density = None
    for i, t in enumerate(terms):
        if t.kind == "similarity":
            total = total + t.weight * scores[..., i]
            norm = norm + t.weight * totals[i]
        elif t.kind == "density":
            part = t.weight * scores[..., i]
            density = part if density is None else density + part
        else:
            cost = cost + t.weight * scores[..., i]
    cost = (norm - total) + cost
    ll = -scale * cost
    return (ll if density is None else ll + density), total / jnp.where(norm > 0, norm, 1.0)
