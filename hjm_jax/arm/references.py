"""References: what frame 0 looked like at the given pose, as the terms compare with it.

Reference histograms are sampled `REFERENCE_DENSITY` times more densely than a particle's
regions; spatial templates keep frame 0's colours sample by sample. Both may drift with
the subject's appearance (`drift_histograms`, `drift_templates`).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, UInt32

from hjm_jax.arm.appearance import bhattacharyya
from hjm_jax.arm.regions import REFERENCE_DENSITY, Geometry
from hjm_jax.arm.terms import Table, histograms, template_colours, template_similarity
from hjm_jax.data.calibration import Camera
from hjm_jax.settings import REGION_KINDS, Appearance, Histogram, Regions


def template_samples(regions: Regions, table: Table) -> int:
    """Samples per template reference (1 when the table has no template)."""
    has = any(REGION_KINDS[t.region].compare == "template" for t in table.references)
    return regions.template_samples**2 if has else 1


def reference_histograms(
    regions: Regions,
    histogram: Histogram,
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
    rows = [jnp.zeros((num_views, histogram.num_cells), jnp.float32)] * len(table.references)
    compares = [REGION_KINDS[t.region].compare for t in table.references]
    image = [k for k, c in enumerate(compares) if c == "histogram"]
    if image:
        refs = tuple(table.references[k] for k in image)
        hist, _ = histograms(
            regions, histogram, frames, cameras, refs, pose, REFERENCE_DENSITY, geometry
        )

        for n, k in enumerate(image):
            rows[k] = hist[n]
    return jnp.stack(rows, axis=1)


def reference_templates(
    regions: Regions,
    table: Table,
    frames: UInt32[Array, "views height width"],
    cameras: Camera,
    pose: Float[Array, "3 3"],
    geometry: Geometry | None = None,
) -> Float[Array, "views references samples 4"]:
    """Frame 0's colours at the samples of each template reference (zeros for the rest):
    (V, R, S, 4), the last channel 1 where the sample was inside the view."""
    num_views = cameras.R.shape[0]
    size = template_samples(regions, table)
    rows = [jnp.zeros((num_views, size, 4), jnp.float32)] * len(table.references)
    for k, t in enumerate(table.references):
        if REGION_KINDS[t.region].compare == "template":
            colours, inside = template_colours(regions, frames, cameras, (t,), pose, geometry)
            rows[k] = jnp.concatenate([colours[0], inside[0][..., None]], axis=-1)
    return jnp.stack(rows, axis=1)


def drift_histograms(
    appearance: Appearance,
    references: Float[Array, "views references cells"],
    now: Float[Array, "views references cells"],
    lost: Bool[Array, " joints"],
) -> Float[Array, "views references cells"]:
    """Appearance drift (Nummiaro et al. 2002): each reference histogram blended towards
    this frame's `now` at rate `drift`, where it still looks like the reference (similarity
    >= `drift_gate`) and no joint is lost; otherwise the reference stays."""
    sim = bhattacharyya(now, references)
    ok = (sim >= appearance.drift_gate) & ~jnp.any(lost)
    blended = (1.0 - appearance.drift) * references + appearance.drift * now
    return jnp.where(ok[..., None], blended, references)


def drift_templates(
    appearance: Appearance,
    template_std: float,
    kernel: Float[Array, " samples"],
    templates: Float[Array, "views references samples 4"],
    now: Float[Array, "views references samples 4"],
    rate: Float[Array, ""],
    lost: Bool[Array, " joints"],
) -> Float[Array, "views references samples 4"]:
    """Templates that follow a travelling body: this frame's colours at the estimate `now`
    blended in at `rate` (the caller's: `template_drift` per template side travelled) where
    both frames see the sample, the template still matches (similarity >= `template_gate`)
    and no joint is lost. The inside flags stay frame 0's."""
    seen = now[..., 3] * templates[..., 3]
    sim = template_similarity(template_std, now[..., :3], now[..., 3], templates, kernel)
    ok = (sim >= appearance.template_gate) & ~jnp.any(lost)
    step = jnp.where(ok[..., None, None], rate * seen[..., None], 0.0)
    colours = templates[..., :3] + step * (now[..., :3] - templates[..., :3])
    return jnp.concatenate([colours, templates[..., 3:]], axis=-1)
