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


def patch_region(settings: Settings, uv: Float[Array, "1 2"], density: int = 1) -> Points:
    """The square around a joint's projection."""
    return appearance.square_points(
        uv[0], side=settings.patch_size, n=settings.patch_samples * density
    )


def limb_region(settings: Settings, uv: Float[Array, "2 2"], density: int = 1) -> Points:
    """The limb rectangle from the parent's projection to the child's, ArmHeight wide."""
    return appearance.rectangle_points(
        uv[0],
        uv[1],
        height=settings.arm_height,
        n_along=settings.samples_along * density,
        n_across=settings.samples_across * density,
    )


# Region samplers by name: (settings, (n, 2) projections of the term's joints, density)
# -> sample points (xs, ys, kernel weights). `settings.REGION_JOINTS` gives each one's n.
REGIONS = {"patch": patch_region, "limb": limb_region}
assert REGIONS.keys() == REGION_JOINTS.keys()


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
    terms = tuple(t for t in settings.terms if set(t.factors) & set(chain.tracked))
    references: list[Term] = []
    reference_of = []
    for t in terms:
        ref = by_name[t.reference] if t.reference else t
        if ref not in references:
            references.append(ref)
        reference_of.append(references.index(ref))
    return Table(terms, tuple(references), tuple(reference_of))


def _sample(
    settings: Settings, terms: tuple[Term, ...], uv: Float[Array, "views joints 2"], density: int
):
    """The view of each region (T*V,) and its samples (T*V, S), padded to one count.
    Regions are ordered term-major: region t*V + v is term t in view v."""
    num_views = uv.shape[0]
    per_term = [
        jax.vmap(lambda p, t=t: REGIONS[t.region](settings, p[np.asarray(t.joints)], density))(uv)
        for t in terms
    ]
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


def _histograms(settings, frames, cameras, terms, pose, density, kind=None):
    """(T, V, cells) histograms of the terms' regions for one arm pose, and (T, V)
    visibility (every joint of the region in front of the camera)."""
    uv, visible = jax.vmap(lambda cam: jax.vmap(project, (None, 0))(cam, pose))(cameras)
    kind = kind or settings.histogram
    views, xs, ys, ws = _sample(settings, terms, uv, density)
    sizes = jnp.stack([cameras.width, cameras.height], axis=-1)
    hist = appearance.region_histograms(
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
    seen = jnp.stack([jnp.all(visible[:, np.asarray(t.joints)], axis=1) for t in terms])
    return hist.reshape(len(terms), uv.shape[0], -1), seen


def reference_histograms(
    settings: Settings,
    table: Table,
    frames: UInt32[Array, "views height width"],
    cameras: Camera,
    pose: Float[Array, "3 3"],
) -> Float[Array, "views references cells"]:
    """Reference histograms of the table's reference regions in every view, from frame 0
    and its given pose, sampled `REFERENCE_DENSITY` times more densely."""
    hist, _ = _histograms(settings, frames, cameras, table.references, pose, REFERENCE_DENSITY)
    return jnp.swapaxes(hist, 0, 1)


def term_scores(
    settings: Settings,
    table: Table,
    which: tuple[int, ...],
    frames: UInt32[Array, "views height width"],
    cameras: Camera,
    references: Float[Array, "views references cells"],
    view_weights: Float[Array, " views"],
    pose: Float[Array, "3 3"],
    kind: str | None = None,
) -> Float[Array, " terms"]:
    """Per term of `which`: the view-weighted sum of its similarities (0 in a view where the
    region's joints are not visible), for one arm pose."""
    terms = tuple(table.terms[i] for i in which)
    hist, seen = _histograms(settings, frames, cameras, terms, pose, 1, kind)
    refs = jnp.swapaxes(references[:, np.asarray([table.reference_of[i] for i in which])], 0, 1)
    sim = jnp.where(seen, appearance.bhattacharyya(hist, refs), 0.0)
    return jnp.sum(sim * view_weights, axis=-1)


def fold(
    terms: tuple[Term, ...],
    scores: Float[Array, "... terms"],
    view_weights: Float[Array, " views"],
    scale: Float[Array, ""],
) -> tuple[Float[Array, "..."], Float[Array, "..."]]:
    """(log-likelihood, similarity) of per-term scores.

    log p(z | x) = -scale * (sum_sim w (V_w - s) + sum_pen w s), V_w the views' total
    weight; the similarity is the weighted mean over the similarity terms (0 without any).
    """
    # Summed term by term, in table order: a few terms, and a fixed order of rounding.
    total = cost = jnp.zeros(scores.shape[:-1], scores.dtype)
    norm = 0.0
    for i, t in enumerate(terms):
        if t.kind == "similarity":
            total = total + t.weight * scores[..., i]
            norm += t.weight
        else:
            cost = cost + t.weight * scores[..., i]
    norm = norm * jnp.sum(view_weights)
    cost = (norm - total) + cost
    return -scale * cost, total / jnp.where(norm > 0, norm, 1.0)
