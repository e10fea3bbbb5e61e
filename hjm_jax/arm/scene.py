"""The scene of a sequence: what the arm model reads from frame 0 and its given pose.

Built once per sequence by the start program; its arrays are traced, so sequences of the same
shapes share one compiled program.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, UInt32

from hjm_jax.arm.references import reference_histograms, reference_templates
from hjm_jax.arm.regions import Geometry, depths, measure_widths
from hjm_jax.arm.terms import Evidence, Scoring, Table, term_table, view_scores
from hjm_jax.data.calibration import Camera
from hjm_jax.joints import Chain
from hjm_jax.settings import PLATE_REGIONS, REGION_KINDS, Proposal, Settings

Frames = UInt32[Array, "views height width"]


class Scene(NamedTuple):
    """Per-sequence arrays the arm model reads (traced, so new sequences do not recompile).

    Attributes:
        cameras: the views, stacked (arrays with a leading view axis V).
        references: (V, R, bins^3) reference histograms of the term table's reference regions.
        templates: (V, R, S, 4) frame 0's colours (and inside flags) at the samples of the
            table's template references.
        bones: (2,) upper-arm and forearm lengths, mm.
        shoulder: (3,) the initial shoulder, the fixed root of `root="fixed"`.
        root_scale: (3, 3) square root of a tracked shoulder's proposal covariance.
        geometry: the limbs' apparent widths and depths at frame 0, which size the regions.
        view_weights: (V,) each view's weight in the likelihood.
        gates: (V, T) a weight per view and term of the table: 1, but for a penalty against
            an image reference 1 - its score at frame 0's given pose (`penalty_gate`).
        likelihood_scale: the likelihood's inverse temperature (`Likelihood.scale`, or
            `keypoint_scale` for a sequence with keypoints).
        lost_similarity: a joint is lost below this best similarity.
        plates: (V, H, W) packed background plates, for the table's "plate" terms (None
            without such terms); plate_ok: (V,) the views that have one.
    """

    cameras: Camera
    references: Float[Array, "views references cells"]
    templates: Float[Array, "views references samples 4"]
    bones: Float[Array, " 2"]
    shoulder: Float[Array, " 3"]
    root_scale: Float[Array, "3 3"]
    geometry: Geometry
    view_weights: Float[Array, " views"]
    gates: Float[Array, "views terms"]
    likelihood_scale: Float[Array, ""]
    lost_similarity: Float[Array, ""]
    plates: UInt32[Array, "views height width"] | None = None
    plate_ok: Bool[Array, " views"] | None = None


def needs_plates(settings: Settings, chain: Chain, views: int) -> bool:
    """Whether the term table of such a sequence has "plate" terms (background plates)."""
    table = term_table(settings.likelihood.terms, chain, False, views)
    return any(t.region in PLATE_REGIONS for t in table.terms)


def scoring(settings: Settings, chain: Chain, keypoints: bool = False, views: int = 1) -> Scoring:
    """How the chain's terms are scored: the settings they read and the active table of a
    sequence of `views` views (with the keypoint terms when it has `keypoints`)."""
    table = term_table(settings.likelihood.terms, chain, keypoints, views)
    return Scoring(settings.regions, settings.histogram, settings.likelihood, table)


def make_scene(
    settings: Settings,
    chain: Chain,
    frame0: Frames,
    cameras: Camera,
    pose: Float[Array, "3 3"],
    view_weights: Float[Array, " views"],
    traced: dict[str, Array],
    keypoints: bool = False,
    plates: tuple[Frames, Bool[Array, " views"]] | None = None,
) -> Scene:
    """The scene of a sequence: references from frame 0 and its given pose, bone lengths,
    the proposal shape, and the traced settings (the term table's, with its keypoint terms
    when the sequence has `keypoints`); `plates` (packed plates, which views have one) where
    the table has "plate" terms."""
    regions, histogram = settings.regions, settings.histogram
    score_with = scoring(settings, chain, keypoints, cameras.R.shape[0])
    table = score_with.table
    bones = jnp.linalg.norm(pose[1:] - pose[:-1], axis=-1)
    if regions.measure_width:
        widths = measure_widths(regions, histogram, frame0, cameras, pose, bones)
    else:
        widths = jnp.full((cameras.R.shape[0], 2), regions.arm_width, jnp.float32)
    geometry = Geometry(widths, depths(cameras, pose))
    references = reference_histograms(regions, histogram, table, frame0, cameras, pose, geometry)
    templates = reference_templates(regions, table, frame0, cameras, pose, geometry)
    plate, plate_ok = plates if plates is not None else (None, None)
    evidence = Evidence(
        frame0, cameras, references, templates, geometry, plates=plate, plate_ok=plate_ok
    )
    # Where keypoints are scored, the images' scale gives way to them (`keypoint_scale`).
    scaled = "keypoint_scale" if table.scores_keypoints else "likelihood_scale"
    return Scene(
        cameras=cameras,
        references=references,
        templates=templates,
        bones=bones,
        shoulder=pose[0],
        root_scale=root_scale_tril(settings.proposal, cameras.R[0]),
        geometry=geometry,
        view_weights=view_weights,
        gates=penalty_gates(score_with, evidence, pose),
        likelihood_scale=jnp.asarray(traced[scaled], jnp.float32),
        lost_similarity=jnp.asarray(traced["lost_similarity"], jnp.float32),
        plates=plate,
        plate_ok=plate_ok,
    )


def penalty_gates(
    scoring: Scoring, evidence: Evidence, pose: Float[Array, "3 3"]
) -> Float[Array, "views terms"]:
    """(V, T): 1 for every term but a penalty against an image reference, which gets 1 - its
    score at frame 0's given pose in that view. A penalty is a claim about this subject
    ("beyond the wrist is not the forearm"); where it already fires at the true pose (a
    hand as bare as the forearm) it would hold the truth back, and counts only as far as it
    does not."""
    table: Table = scoring.table
    num_views, num_terms = evidence.cameras.R.shape[0], len(table.terms)
    gated = tuple(
        i
        for i, t in enumerate(table.terms)
        if scoring.likelihood.penalty_gate
        and t.kind == "penalty"
        and REGION_KINDS[t.region].compare == "histogram"
    )
    gates = jnp.ones((num_views, num_terms), jnp.float32)
    if not gated:
        return gates
    scores = view_scores(scoring, gated, evidence, pose)
    return gates.at[:, np.asarray(gated)].set(jnp.clip(1.0 - scores, 0.0, 1.0).T)


def root_scale_tril(
    proposal: Proposal, camera_rotation: Float[Array, "3 3"]
) -> Float[Array, "3 3"]:
    """Square root of the shoulder proposal: wide across the first view, narrow along it."""
    variances = [
        proposal.root_variance_across,
        proposal.root_variance_across,
        proposal.root_variance_along,
    ]
    std = jnp.sqrt(jnp.array(variances, jnp.float32))
    # Covariance R^T diag(s^2) R; R^T diag(s) is a square root of it (lower-triangularity is
    # not needed by `perturb`).
    return camera_rotation.T * std[None, :]
