"""Views weighed per term by what they see of its region (`Likelihood.view_weighting`)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from hjm_jax.arm import appearance
from hjm_jax.arm.regions import (
    Geometry,
    depths,
    edge_pairs,
    limb_of,
    project_pose,
    region_points,
    region_widths,
    view_sizes,
)
from hjm_jax.data.calibration import Camera
from hjm_jax.settings import REGION_KINDS, Regions, Term


def view_visibility(
    regions: Regions,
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
    and a keypoint are seen everywhere (1)."""
    uv, visible = project_pose(cameras, pose)
    z = depths(cameras, pose)
    sizes = view_sizes(cameras)
    widths = region_widths(regions, terms, cameras, pose, geometry)
    rows = []
    for i, t in enumerate(terms):
        kind = REGION_KINDS[t.region]
        if kind.compare in ("prior", "keypoint"):  # no region: every view weighs in
            rows.append(jnp.ones(uv.shape[0], jnp.float32))
            continue
        joints = np.asarray(t.joints)
        if kind.compare == "edges":
            pts = jnp.concatenate(edge_pairs(regions, t, uv, widths[:, i]), axis=1)
            xs, ys, ws = pts[..., 0], pts[..., 1], jnp.ones(pts.shape[:2], jnp.float32)
        else:
            xs, ys, ws = region_points(regions, t, uv, widths[:, i], 1)
        inside = appearance.in_view(sizes[:, None, :], xs, ys)
        share = jnp.sum(jnp.where(inside, ws, 0.0), -1) / jnp.maximum(jnp.sum(ws, -1), 1e-6)
        if kind.along_limb:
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
