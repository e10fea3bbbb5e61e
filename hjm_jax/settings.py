"""The filters' settings, by component, with this project's measured defaults.

Each component is a small hashable NamedTuple read by the module it belongs to: `Dynamics`
(eq. 8, the velocity model), `Proposal`, `Regions` (where the terms sample the image),
`Histogram`, `Appearance` (references that follow the subject), `Likelihood` (the table of
terms and its fold), `Search` (annealed layers), `Estimator`, `Refinement`, `Resampling`,
`Recovery`. `Settings` only groups them. Most fields shape the compiled program and are
static; the three in `TRACED` (`likelihood.scale` and `keypoint_scale`,
`recovery.lost_similarity`) are numbers the program reads from the scene's arrays, so
sequences that differ only in them share one compiled program and one batch.

The settings files of earlier versions named every field flat (`bins = 6`,
`likelihood_scale = 20.0`): `FLAT` maps those names to their component, and
`Settings(bins=6)` and `settings.replace(bins=6)` take them too.

The likelihood is a table of `Term`s: each names the region it samples, the arm joints the
region is drawn between, the tracked joints whose factor it enters, its weight, and whether it
is a similarity (higher is better) or a penalty. The HJM filter's per-joint factors and the
naive filter's whole-chain likelihood are both folds over this one table.

NumPy-free and JAX-free: the command line validates settings before JAX is imported.
"""

from __future__ import annotations

from typing import Any, NamedTuple

from hjm_jax.errors import InputError
from hjm_jax.filters.recovery import Recovery

RESAMPLERS = ("systematic", "stratified", "multinomial")
VELOCITY_MODELS = ("ar2", "constant", "none")
INTERPOLATIONS = ("bilinear", "nearest")
HISTOGRAMS = ("hard", "soft")
TERM_KINDS = ("similarity", "penalty", "density")
ESTIMATORS = ("mode", "mean")
VIEW_WEIGHTINGS = ("none", "visibility")
PROPOSALS = ("fixed", "motion")
TORSO_USES = ("auto", "off")


class RegionKind(NamedTuple):
    """What a region kind is, apart from its sampler (`hjm_jax.arm.regions.SAMPLERS`).

    Attributes:
        arity: how many arm joints it is drawn from.
        compare: how its samples are scored: "histogram" (Bhattacharyya with a reference
            histogram), "template" (sample by sample with frame 0), "edges" (colour contrast
            across a limb's sides: no reference), "prior" (a penalty on the pose itself,
            no image), "keypoint" (a robust density of the joint's 2D detection: no image)
            or "plate" (sample by sample, how unlike the view's background plate).
        along_limb: drawn along a limb, so a view that sees the limb end-on sees little of it.
    """

    arity: int
    compare: str
    along_limb: bool = False


# Every region kind by name: adding one is an entry here and its sampler.
REGION_KINDS = {
    "patch": RegionKind(1, "histogram"),
    "limb": RegionKind(2, "histogram", along_limb=True),
    "disc": RegionKind(1, "histogram"),
    "beyond": RegionKind(2, "histogram", along_limb=True),
    "template": RegionKind(1, "template"),
    "edges": RegionKind(2, "edges", along_limb=True),
    "flexion": RegionKind(3, "prior"),
    "keypoint": RegionKind(1, "keypoint"),
    "foreground": RegionKind(2, "plate", along_limb=True),
}
COMPARES = ("histogram", "template", "edges", "prior", "keypoint", "plate")
REGION_JOINTS = {name: kind.arity for name, kind in REGION_KINDS.items()}
PRIOR_REGIONS = tuple(name for name, kind in REGION_KINDS.items() if kind.compare == "prior")
KEYPOINT_REGIONS = tuple(n for n, kind in REGION_KINDS.items() if kind.compare == "keypoint")
PLATE_REGIONS = tuple(n for n, kind in REGION_KINDS.items() if kind.compare == "plate")
# Arm joints, in SPEC's order: the seed's j0, j1, j2.
SHOULDER, ELBOW, WRIST = 0, 1, 2


class Term(NamedTuple):
    """One likelihood term: a region of the image compared with a reference from frame 0.

    Attributes:
        name: unique within the table.
        region: the sampler, a key of `REGION_JOINTS`: "patch" (a square around one joint),
            "limb" (the rectangle between two joints), "disc" (around one joint), "beyond"
            (the limb's continuation past its child joint), "template" (a square compared
            sample by sample with frame 0), "edges" (the colour contrast across a limb's long
            sides); or a prior on the pose with no image: "flexion" (the elbow
            past the human range, radians).
        joints: the arm joints the region is drawn from (parent first for two).
        factors: the arm joints whose HJM factor includes the term. A factor may include a
            term that reaches below its joint: the lower joints are then predicted from the
            hypothesis (e.g. the shoulder's factor scores the upper arm to a predicted elbow).
        weight: multiplies the term's score in the log-likelihood.
        kind: "similarity" (Bhattacharyya with the reference; enters the normaliser, the lost
            test and the reported similarity) or "penalty" (a similarity that should be low:
            subtracted, e.g. the region beyond a limb's end looking like the limb).
        reference: the term whose frame-0 region is this term's reference ("" for its own).
        max_views: scored only in sequences of at most this many views (0: any number).
    """

    name: str
    region: str
    joints: tuple[int, ...]
    factors: tuple[int, ...]
    weight: float = 1.0
    kind: str = "similarity"
    reference: str = ""
    max_views: int = 0


# The seed's likelihood: the limb rectangles' colour histograms (upper arm for the elbow,
# forearm for the wrist), plus, for a tracked shoulder, a patch around it and the upper arm to
# the elbow it carries.
SEED_TERMS = (
    Term("shoulder_patch", "patch", (SHOULDER,), factors=(SHOULDER,)),
    Term("upper_arm", "limb", (SHOULDER, ELBOW), factors=(SHOULDER, ELBOW)),
    Term("forearm", "limb", (ELBOW, WRIST), factors=(WRIST,)),
)

# Every built-in term by name: the seed's, and the additions for real footage. Each is
# switchable (leave it out of `Likelihood.terms`); weights and factors were set by measurement
# (benchmarks/ablation.py, docs/records). The forearm enters the elbow's factor too: an elbow
# hypothesis carries the wrist with it, and the forearm (not the upper arm against a torso of
# the same cloth) is what tells elbows apart.
TERMS = {
    t.name: t
    for t in (
        *SEED_TERMS[:2],
        Term("forearm", "limb", (ELBOW, WRIST), factors=(ELBOW, WRIST)),
        Term("shoulder_template", "template", (SHOULDER,), factors=(SHOULDER,)),
        Term("elbow_disc", "disc", (ELBOW,), factors=(ELBOW,), weight=0.5),
        Term("hand_disc", "disc", (WRIST,), factors=(WRIST,), weight=0.5),
        # Half the discs' weight: a hand as bare as the forearm makes the penalty fire at the
        # true wrist too (gated by frame 0, `Likelihood.penalty_gate`, but not to nothing)
        # (docs/records/2026-12-16-penalty-beyond-the-wrist.md).
        Term(
            "forearm_beyond",
            "beyond",
            (ELBOW, WRIST),
            factors=(WRIST,),
            weight=0.25,
            kind="penalty",
            reference="forearm",
        ),
        Term(
            "flexion",
            "flexion",
            (SHOULDER, ELBOW, WRIST),
            factors=(WRIST,),
            weight=5.0,
            kind="penalty",
        ),
        # The colour contrast across the upper arm's long sides: where the sleeve lies over a
        # torso of the same cloth its histogram cannot place the elbow, but its outline (the
        # shading at its sides) still can (docs/records/2026-12-16-upper-arm-outline.md).
        Term("upper_arm_edges", "edges", (SHOULDER, ELBOW), factors=(SHOULDER, ELBOW), weight=0.5),
        # The region past the elbow along the upper arm must not look like the upper arm:
        # where the forearm folds back over the upper arm an elbow placed halfway along the
        # fold scores its limbs and disc as well as the true one, but the sleeve continues
        # beyond it. Gated by frame 0 as the forearm's
        # (docs/records/2026-12-17-penalty-beyond-the-elbow.md). One view only: where several
        # views see the fold it holds the elbow back (measured on real motion, three views:
        # elbow 147 mm with it, 131 without; one view: 32 px with it, 41 without)
        # (docs/records/2026-12-18-terms-by-view-count.md).
        Term(
            "upper_arm_beyond",
            "beyond",
            (SHOULDER, ELBOW),
            factors=(ELBOW,),
            weight=0.25,
            kind="penalty",
            reference="upper_arm",
            max_views=1,
        ),
        # With static cameras, a limb's samples must not look like the view's background
        # plate (`hjm_jax.data.plates`: the median of frames across the recording).
        Term("upper_arm_foreground", "foreground", (SHOULDER, ELBOW), factors=(SHOULDER, ELBOW)),
        Term("forearm_foreground", "foreground", (ELBOW, WRIST), factors=(ELBOW, WRIST)),
        # Each joint's own 2D detections, where the sequence has keypoints (a log density in
        # every view that has them; `Likelihood.keypoint_*`). Without keypoints they are
        # left out of the table.
        *(
            Term(f"{joint}_keypoint", "keypoint", (j,), factors=(j,), weight=3.0, kind="density")
            for j, joint in enumerate(("shoulder", "elbow", "wrist"))
        ),
    )
}
# The default likelihood (the seed's shoulder patch gives way to the template).
DEFAULT_TERMS = tuple(
    TERMS[n]
    for n in (
        "upper_arm",
        "forearm",
        "shoulder_template",
        "elbow_disc",
        "hand_disc",
        "forearm_beyond",
        "flexion",
        "upper_arm_edges",
        "upper_arm_beyond",
        "shoulder_keypoint",
        "elbow_keypoint",
        "wrist_keypoint",
    )
)


class Dynamics(NamedTuple):
    """Eq. (8), x_t = x_(t-1) + v_t with v_t ~ N(mu, diag(step_variance)), and the velocity
    model mu of eqs. (11)-(12) (`hjm_jax.arm.dynamics`).

    Attributes:
        step_variance: eq. (8)'s Sigma, the diagonal of the step's covariance, mm^2 per frame.
        keypoint_step_variance: Sigma instead where keypoints are scored in several views:
            the detections hold the arm while a wider step keeps up with a fast limb (one
            view keeps `step_variance`: docs/records/2026-12-25-keypoint-step-variance.md).
        velocity: "ar2" (least squares, eqs. 11-12), "constant" or "none".
        ar_history: frames of relative-velocity history the AR(2) fit uses.
        ar_ridge: ridge towards constant velocity, relative to the data's scale.
        ar_max_root: the AR(2) recursion's roots are kept within this modulus.
        max_speed: mm per frame: the predicted velocity is clipped to this norm.
        depth_velocity_gain: with one view, the gain on the predicted relative velocity along
            its optical axis (one view's depth velocity is mostly its estimates' drift, and
            extrapolating it makes the drift run away); several views see depth: gain 1.
    """

    step_variance: tuple[float, float, float] = (40.0, 40.0, 40.0)
    keypoint_step_variance: tuple[float, float, float] = (160.0, 160.0, 160.0)
    velocity: str = "ar2"
    ar_history: int = 32
    ar_ridge: float = 0.1
    ar_max_root: float = 0.98
    max_speed: float = 80.0
    depth_velocity_gain: float = 0.0


class Proposal(NamedTuple):
    """How a joint's particles are drawn around their prediction (`hjm_jax.arm.model`).

    Attributes:
        root_variance_across, root_variance_along: a tracked shoulder's step variances,
            mm^2 per frame, across and along the first view's ray (one view sees little
            along it).
        shape: "fixed", eq. (8)'s noise alone; "motion" adds, per joint and frame,
            `motion_gain` times the running covariance of the velocity model's recent
            residuals and a spread along the predicted velocity (`motion_along` of its
            speed, a std), the added part's component along the first view's ray scaled by
            `motion_depth` with one view; std at most `motion_max` mm per axis.
        wide_fraction, wide_std: with several views, a share of the elbow's and wrist's
            particles drawn `wide_std` mm per axis around the prediction (heavy tails: a
            punch from rest moves the wrist 50-130 mm in a frame), from that prior itself,
            so with no weight correction; not with one view, where wide draws find the
            arm's look-alikes and mirror images in depth.
        image_fraction: a share of the particles of the joint that `image_term` ends at,
            drawn where the first view looks like that term's reference (ICONDENSATION,
            `hjm_jax.arm.seeding`), over `image_grid`^2 cells weighted
            exp(`image_sharpness` * back-projection), importance-corrected; 0: off.
        keypoint_fraction: where the sequence has keypoints, a share of the elbow's and
            wrist's particles drawn where their detection's ray (in the view most confident
            of it) meets the bone sphere, near or far, importance-corrected; 0: off. With
            keypoints present it takes the place of `image_fraction`. A tracked shoulder
            has no sphere and no such draws (drawn on its ray at the predicted depth they
            did not pay: docs/records/2026-12-19-shoulder-keypoint-draws.md).
        keypoint_tail, keypoint_tail_std: with one view and keypoint draws, the elbow's and
            wrist's motion prior is a mixture: a share `keypoint_tail` of it `keypoint_tail_std`
            mm per axis around the prediction. No particle is drawn from that tail (wide
            draws find mirror images in depth); it weighs the keypoint draws far from the
            prediction, which a fast limb needs (docs/records/2026-12-25-one-view-tail.md).
    """

    root_variance_across: float = 40.0
    root_variance_along: float = 4.0
    shape: str = "motion"
    motion_gain: float = 1.0
    motion_along: float = 0.3
    motion_depth: float = 0.3
    motion_max: float = 60.0
    wide_fraction: float = 0.1
    wide_std: float = 60.0
    image_fraction: float = 0.0
    image_term: str = "hand_disc"
    image_grid: int = 16
    image_sharpness: float = 20.0
    keypoint_fraction: float = 0.2
    keypoint_tail: float = 0.2
    keypoint_tail_std: float = 20.0


class Regions(NamedTuple):
    """Where the terms sample the image (`hjm_jax.arm.likelihood`). Sizes are in limb widths
    unless named otherwise: each limb's apparent width is read off frame 0 per view
    (`measure_width`), else `arm_width`, and with several views follows the limb's depth
    (`follow_depth`: they see it, and a body walking towards a camera grows in it).

    Attributes:
        arm_width: the seed's ArmHeight: a limb's width in px when it is not measured.
        measure_width: read each limb's width off frame 0.
        width_edge: a strip stops being the limb below this similarity to its axis.
        follow_depth: with several views, widths follow each limb's depth (z0 / z).
        limb_fill: the limb rectangle's height over the limb's width.
        disc_scale: a disc's radius over its limb's width.
        beyond: length of the region beyond a limb's end, in widths.
        edge_offset: region "edges": the contrast is taken this many widths either side.
        samples_along, samples_across: samples of a limb rectangle.
        patch_size, patch_samples: the seed's square around a joint: side in px, samples
            per side.
        template_scale, template_samples: the spatial template's side in limb widths and
            its samples per side.
    """

    arm_width: float = 10.0
    measure_width: bool = True
    width_edge: float = 0.5
    follow_depth: bool = True
    limb_fill: float = 0.7
    disc_scale: float = 0.6
    beyond: float = 1.5
    edge_offset: float = 0.25
    samples_along: int = 12
    samples_across: int = 4
    patch_size: float = 12.0
    patch_samples: int = 6
    template_scale: float = 4.0
    template_samples: int = 8


class Histogram(NamedTuple):
    """Colour histograms (`hjm_jax.arm.appearance`).

    Attributes:
        bins: per colour channel; a histogram has bins^3 cells.
        bandwidth: the soft histogram's kernel std, in bins.
        kind: the histogram that weights the particles, "hard" or "soft" (gradients always
            use the soft one).
        interpolation: pixel sampling for weighting, "nearest" or "bilinear" (the soft path
            always samples bilinearly).
    """

    bins: int = 8
    bandwidth: float = 0.5
    kind: str = "hard"
    interpolation: str = "nearest"

    @property
    def num_cells(self) -> int:
        return self.bins**3


class Appearance(NamedTuple):
    """References that follow the subject (`hjm_jax.arm.model`).

    Attributes:
        drift, drift_gate: each reference histogram is blended towards the estimate's region
            at rate `drift` per frame where it still matches (similarity >= `drift_gate`)
            and no joint is lost; 0: off.
        template_drift, template_gate: with one view, the shoulder template's colours at the
            estimate are blended in at `template_drift` per template side the shoulder
            travels (parallax slides the torso behind a travelling shoulder; a standing body
            keeps frame 0's), where it still matches (similarity >= `template_gate`).
        template_fade: with several views and keypoints, the shoulder template's weight
            is exp(-(d / (template_fade * side))^2), d the shoulder's distance from its
            frame-0 place, side the template's in mm at frame 0: frame 0's square holds
            background that a static camera still shows where the shoulder was, and it
            holds a travelling shoulder back; a shoulder that stays keeps the template
            whole. Without keypoints the template is the best a travelling shoulder has,
            and fading it lost more than it gained
            (docs/records/2026-12-20-template-fade.md); 0: off.
    """

    drift: float = 0.02
    drift_gate: float = 0.7
    template_drift: float = 2.5
    template_gate: float = 0.3
    template_fade: float = 1.0


class Likelihood(NamedTuple):
    """The likelihood: the table of terms and its fold (`hjm_jax.arm.likelihood`),

        log p(z | x) = -scale * (sum over similarity terms and views of w (1 - similarity)
                                 + sum over penalty terms and views of w penalty)
                       + sum over density terms and views of w log-density.

    Attributes:
        terms: the table (`TERMS` by name, or `Term`s of one's own).
        scale: the inverse temperature above; traced (read as data, not compiled in).
        keypoint_scale: the scale instead where the sequence has keypoints: the detections
            carry the arm and the images refine it; a colour histogram that prefers the
            torso or the other arm (cloth or skin of the same colour) no longer outweighs
            them (docs/records/2026-12-20-template-fade.md); traced.
        penalty_gate: a penalty against an image reference counts in each view only as far
            as it does not already fire at frame 0's given pose ("beyond the wrist is not
            the forearm" is false of a bare forearm, whose hand looks like it).
        view_weighting: "visibility": per term and frame, each view weighted by the share of
            the term's region it sees at the cloud's centre (for a limb, times how much of
            its length it sees), the weights keeping each term's total; "none": summed.
        template_std: the colour difference (grey levels, a std) at which a template sample
            matches exp(-1/2).
        max_flexion: degrees: the elbow's human range ends here (the "flexion" prior).
        keypoint_std: a keypoint detector's error, mm at the joint's frame-0 depth (in each
            view std * focal length / depth px, at least 1 px).
        keypoint_outlier: the density's floor, relative to its peak: a detection farther
            than about sqrt(-2 log(outlier)) stds is an outlier, whatever its distance.
        keypoint_swap: the prior probability that a detection of the other arm is this one
            (detectors swap left and right): the nearer of the two explains a hypothesis.
        keypoint_untangle: with three views or more, each frame's views whose detections
            have the arms swapped, a minority, are relabelled first: those the others'
            triangulated arms explain better swapped (`terms.untangle_swaps`), so that a
            hypothesis cannot take this arm from one view and the other from another
            (docs/records/2026-12-25-swaps-untangled-across-views.md).
        keypoint_untangle_time: before tracking, each view's runs of frames whose detections
            have the arms swapped are relabelled, read off the whole recording: where the
            arms' detections jump to each other's places and back (`data.swaps`), frame 0
            anchored at the initial pose (docs/records/2026-12-25-swaps-untangled-in-time.md).
        keypoint_lost_confidence: a joint its detections see is lost (`Recovery`) where the
            particle the weights prefer misses every detection of at least this confidence,
            beyond the distance where their density meets the outlier floor (about 3 stds):
            the track has left the detections, and its search widens until it finds them
            again (docs/records/2026-12-20-keypoints-flag-lost-tracks.md); above 1: never.
        plate_contrast: a "foreground" sample this far from the background plate's colour
            (a share of the RGB cube's diagonal) counts as wholly unlike it.
    """

    terms: tuple[Term, ...] = DEFAULT_TERMS
    scale: float = 20.0
    keypoint_scale: float = 10.0
    penalty_gate: bool = True
    view_weighting: str = "visibility"
    template_std: float = 30.0
    max_flexion: float = 155.0
    keypoint_std: float = 60.0
    keypoint_outlier: float = 0.01
    keypoint_swap: float = 0.1
    keypoint_untangle: bool = True
    keypoint_untangle_time: bool = True
    keypoint_lost_confidence: float = 0.5
    plate_contrast: float = 0.1


class Search(NamedTuple):
    """Annealed layers per joint and frame (`hjm_jax.filters.hjm`; 1 is the seed's single
    layer): re-weight by a softened likelihood (its ESS kept at `layer_ess` N), resample,
    perturb with noise shrunk by `layer_shrink` per layer; the last layer weights by the
    likelihood itself."""

    layers: int = 1
    layer_shrink: float = 0.5
    layer_ess: float = 0.5


class Estimator(NamedTuple):
    """A joint's estimate from its weighted particles.

    Attributes:
        kind: "mode" climbs from the best particle to the cloud's dominant mode (weighted
            mean shift), so two depth branches are not averaged into a pose that is
            neither; "mean" is eq. (10).
        bandwidth: the mean shift's Gaussian kernel std, mm.
        steps: mean-shift steps.
        onto_sphere: the estimate is put back onto the bone-length sphere.
    """

    kind: str = "mode"
    bandwidth: float = 30.0
    steps: int = 4
    onto_sphere: bool = True


class Refinement(NamedTuple):
    """Gradient refinement (optax, `hjm_jax.arm.model`): after a joint's estimate, `steps`
    normalised gradient steps of its factor's soft-histogram log-likelihood, the first
    `first_step` mm long, each `decay` of the last, kept on the bone-length sphere; the best
    point met is kept. 0 steps: off."""

    steps: int = 0
    first_step: float = 4.0
    decay: float = 0.7


class Torso(NamedTuple):
    """The torso as the hierarchy's root (`hjm_jax.body.torso`): tracked when `use` is
    "auto" and init.json holds a torso point beside the arm (the other shoulder, `neck` or
    `pelvis`; both arms always have one), each shoulder then a child of its place on it.

    Attributes:
        use: "auto" or "off" (every shoulder a free root).
        position_std: the centre's random walk per frame and axis across the first view, mm.
        depth_std: the same along the first view's axis, mm.
        rotation_std: the rotation vector's per frame and axis, rad.
        velocity_gain: the share of the last frame's motion predicted for the next.
        max_speed: the predicted centre's motion is capped at this, mm per frame.
        shrug_std: how far a shoulder strays from its place on the torso, mm.
        width: the body rectangle's width (neck to pelvis), mm.
        body_weight: the body rectangle's weight in the torso's likelihood.
    """

    use: str = "off"
    position_std: float = 10.0
    depth_std: float = 3.0
    rotation_std: float = 0.03
    velocity_gain: float = 0.8
    max_speed: float = 60.0
    shrug_std: float = 25.0
    width: float = 300.0
    body_weight: float = 1.0


class Resampling(NamedTuple):
    """`method`: "systematic", "stratified" or "multinomial"; resample when the ESS is below
    `threshold` N (1.0: every frame)."""

    method: str = "systematic"
    threshold: float = 1.0


class Compile(NamedTuple):
    """How the chunk program is compiled. `fast_frames`: with XLA's CPU fusion emitters, the
    frames take about 30 % less time and the first call compiles 1.5-2.5 s longer
    (measured: docs/records/2026-12-20-first-call-pipelined.md); worth it for long videos and
    batches, whose compilation the command line's cache keeps. The tracks differ from those
    without by rounding (a particle filter's random paths then part), not in accuracy."""

    fast_frames: bool = False


COMPONENTS = {
    "dynamics": Dynamics,
    "proposal": Proposal,
    "regions": Regions,
    "histogram": Histogram,
    "appearance": Appearance,
    "likelihood": Likelihood,
    "search": Search,
    "estimator": Estimator,
    "refinement": Refinement,
    "resampling": Resampling,
    "recovery": Recovery,
    "torso": Torso,
    "compile": Compile,
}

# The flat names of earlier versions' settings (and files): name -> (component, field).
FLAT = {
    "sigma": ("dynamics", "step_variance"),
    "velocity": ("dynamics", "velocity"),
    "ar_history": ("dynamics", "ar_history"),
    "ar_ridge": ("dynamics", "ar_ridge"),
    "ar_max_root": ("dynamics", "ar_max_root"),
    "max_speed": ("dynamics", "max_speed"),
    "depth_velocity_gain": ("dynamics", "depth_velocity_gain"),
    "root_sigma_across": ("proposal", "root_variance_across"),
    "root_sigma_along": ("proposal", "root_variance_along"),
    "proposal": ("proposal", "shape"),
    "motion_gain": ("proposal", "motion_gain"),
    "motion_along": ("proposal", "motion_along"),
    "motion_depth": ("proposal", "motion_depth"),
    "motion_max": ("proposal", "motion_max"),
    "wide_fraction": ("proposal", "wide_fraction"),
    "wide_sigma": ("proposal", "wide_std"),
    "image_fraction": ("proposal", "image_fraction"),
    "image_term": ("proposal", "image_term"),
    "image_grid": ("proposal", "image_grid"),
    "image_sharpness": ("proposal", "image_sharpness"),
    "arm_height": ("regions", "arm_width"),
    "measure_width": ("regions", "measure_width"),
    "width_edge": ("regions", "width_edge"),
    "width_with_depth_views": ("regions", "follow_depth"),
    "limb_fill": ("regions", "limb_fill"),
    "disc_scale": ("regions", "disc_scale"),
    "beyond": ("regions", "beyond"),
    "edge_offset": ("regions", "edge_offset"),
    "samples_along": ("regions", "samples_along"),
    "samples_across": ("regions", "samples_across"),
    "patch_size": ("regions", "patch_size"),
    "patch_samples": ("regions", "patch_samples"),
    "template_scale": ("regions", "template_scale"),
    "template_samples": ("regions", "template_samples"),
    "bins": ("histogram", "bins"),
    "bandwidth": ("histogram", "bandwidth"),
    "histogram": ("histogram", "kind"),
    "interpolation": ("histogram", "interpolation"),
    "drift": ("appearance", "drift"),
    "drift_gate": ("appearance", "drift_gate"),
    "template_drift": ("appearance", "template_drift"),
    "template_gate": ("appearance", "template_gate"),
    "terms": ("likelihood", "terms"),
    "likelihood_scale": ("likelihood", "scale"),
    "penalty_gate": ("likelihood", "penalty_gate"),
    "view_weighting": ("likelihood", "view_weighting"),
    "template_sigma": ("likelihood", "template_std"),
    "max_flexion": ("likelihood", "max_flexion"),
    "layers": ("search", "layers"),
    "layer_shrink": ("search", "layer_shrink"),
    "layer_ess": ("search", "layer_ess"),
    "estimator": ("estimator", "kind"),
    "mode_bandwidth": ("estimator", "bandwidth"),
    "mode_steps": ("estimator", "steps"),
    "project_estimate": ("estimator", "onto_sphere"),
    "refine_steps": ("refinement", "steps"),
    "refine_rate": ("refinement", "first_step"),
    "refine_decay": ("refinement", "decay"),
    "resampler": ("resampling", "method"),
    "resample_threshold": ("resampling", "threshold"),
    "lost_similarity": ("recovery", "lost_similarity"),
}
# The fields the compiled program reads as data (from the scene), by the names `traced` gives
# them: name -> (component, field).
TRACED = {
    "likelihood_scale": ("likelihood", "scale"),
    "keypoint_scale": ("likelihood", "keypoint_scale"),
    "lost_similarity": ("recovery", "lost_similarity"),
}


class _Components(NamedTuple):
    dynamics: Dynamics = Dynamics()
    proposal: Proposal = Proposal()
    regions: Regions = Regions()
    histogram: Histogram = Histogram()
    appearance: Appearance = Appearance()
    likelihood: Likelihood = Likelihood()
    search: Search = Search()
    estimator: Estimator = Estimator()
    refinement: Refinement = Refinement()
    resampling: Resampling = Resampling()
    recovery: Recovery = Recovery()
    torso: Torso = Torso()
    compile: Compile = Compile()
    block_size: int = 4096  # the naive filter scores its N^K particles in blocks of this many


class Settings(_Components):
    """Settings of the HJM and naive filters: one component per part of the tracker.

    `Settings(histogram=Histogram(bins=6))`; the flat names of `FLAT` are taken too:
    `Settings(bins=6)`, `settings.replace(bins=6, layers=2)`.
    """

    __slots__ = ()

    def __new__(cls, *args: Any, **changes: Any) -> Settings:
        components = {k: v for k, v in changes.items() if _is_component(k, v)}
        flat = {k: v for k, v in changes.items() if k not in components}
        out = super().__new__(cls, *args, **components)
        return out.replace(**flat) if flat else out

    def replace(self, **changes: Any) -> Settings:
        """These settings with components, or fields by their flat names (`FLAT`), changed."""
        parts = self._asdict()
        for key, value in changes.items():
            if _is_component(key, value):
                parts[key] = value
            elif key in FLAT:
                component, field = FLAT[key]
                parts[component] = parts[component]._replace(**{field: value})
            else:
                raise InputError(f"settings: unknown setting {key!r} (see hjm.Settings)")
        return self._make(parts.values())

    @staticmethod
    def paper(**changes: Any) -> Settings:
        """The seed paper's filter: its limb-histogram likelihood (ArmHeight-wide
        rectangles, no other term), the dynamics' proposal alone, one layer, the views
        summed, and the weighted-mean estimate, eq. (10)."""
        seed = Settings(
            regions=Regions(measure_width=False, follow_depth=False, limb_fill=1.0),
            likelihood=Likelihood(terms=SEED_TERMS, view_weighting="none"),
            estimator=Estimator(kind="mean"),
            proposal=Proposal(shape="fixed", wide_fraction=0.0, image_fraction=0.0),
            appearance=Appearance(drift=0.0),
        )
        return seed.replace(**changes)

    def validate(self) -> Settings:
        """Raise InputError for a setting outside its domain; return it hashable (tuples)."""
        d, p, r, h = self.dynamics, self.proposal, self.regions, self.histogram
        a, lk, se, e = self.appearance, self.likelihood, self.search, self.estimator
        rf, rs, rc = self.refinement, self.resampling, self.recovery
        _one_of("resampling.method", rs.method, RESAMPLERS)
        _one_of("dynamics.velocity", d.velocity, VELOCITY_MODELS)
        _one_of("histogram.interpolation", h.interpolation, INTERPOLATIONS)
        _one_of("histogram.kind", h.kind, HISTOGRAMS)
        _one_of("estimator.kind", e.kind, ESTIMATORS)
        _one_of("likelihood.view_weighting", lk.view_weighting, VIEW_WEIGHTINGS)
        _one_of("proposal.shape", p.shape, PROPOSALS)
        _one_of("torso.use", self.torso.use, TORSO_USES)
        if not isinstance(self.compile.fast_frames, bool):
            raise InputError("settings.compile.fast_frames: must be true or false")
        if min(p.motion_gain, p.motion_along, p.motion_depth) < 0 or not p.motion_max > 0:
            raise InputError(
                "settings.proposal.motion_gain, motion_along and motion_depth must be at "
                "least 0, motion_max positive"
            )
        if rf.steps < 0:
            raise InputError("settings.refinement.steps: must be at least 0")
        if not rf.first_step > 0 or not 0 < rf.decay <= 1:
            raise InputError("settings.refinement.first_step must be positive, decay in (0, 1]")
        positive = [
            ("regions", "limb_fill"),
            ("regions", "disc_scale"),
            ("regions", "beyond"),
            ("regions", "template_scale"),
            ("regions", "edge_offset"),
            ("estimator", "bandwidth"),
            ("likelihood", "template_std"),
            ("likelihood", "scale"),
            ("likelihood", "keypoint_scale"),
            ("likelihood", "keypoint_std"),
            ("likelihood", "keypoint_outlier"),
            ("likelihood", "plate_contrast"),
            ("torso", "position_std"),
            ("torso", "depth_std"),
            ("torso", "rotation_std"),
            ("torso", "max_speed"),
            ("torso", "shrug_std"),
            ("torso", "width"),
        ]
        for component, name in positive:
            if not getattr(getattr(self, component), name) > 0:
                raise InputError(f"settings.{component}.{name}: must be positive")
        if not 0 <= self.torso.velocity_gain <= 1 or not self.torso.body_weight >= 0:
            raise InputError(
                "settings.torso.velocity_gain must be in [0, 1], body_weight at least 0"
            )
        if not 0 <= lk.keypoint_swap < 1:
            raise InputError("settings.likelihood.keypoint_swap: must be in [0, 1)")
        if not lk.keypoint_lost_confidence >= 0:
            raise InputError("settings.likelihood.keypoint_lost_confidence: must be at least 0")
        if not 0 < r.width_edge < 1:
            raise InputError("settings.regions.width_edge: must be between 0 and 1")
        if not 0 <= p.keypoint_tail < 1 or not p.keypoint_tail_std > 0:
            raise InputError(
                "settings.proposal.keypoint_tail: must be in [0, 1), keypoint_tail_std > 0"
            )
        if not 0 <= p.image_fraction < 1 or not 0 <= p.keypoint_fraction < 1:
            raise InputError(
                "settings.proposal.image_fraction and keypoint_fraction: must be in [0, 1)"
            )
        if p.image_fraction > 0 and p.image_term not in {t.name for t in lk.terms}:
            raise InputError(
                f"settings.proposal.image_term: {p.image_term!r} is not among "
                "settings.likelihood.terms (image_fraction draws where the image looks like it)"
            )
        if not 0 <= p.wide_fraction < 1 or not p.wide_std > 0:
            raise InputError("settings.proposal.wide_fraction must be in [0, 1), wide_std positive")
        if p.image_grid < 2 or not p.image_sharpness >= 0:
            raise InputError(
                "settings.proposal.image_grid must be at least 2, image_sharpness >= 0"
            )
        if not 0 <= a.drift < 1 or not 0 <= a.drift_gate <= 1:
            raise InputError("settings.appearance.drift must be in [0, 1), drift_gate in [0, 1]")
        if not a.template_drift >= 0 or not 0 <= a.template_gate <= 1 or not a.template_fade >= 0:
            raise InputError(
                "settings.appearance.template_drift and template_fade must be >= 0,"
                " template_gate in [0, 1]"
            )
        if se.layers < 1:
            raise InputError("settings.search.layers: must be at least 1")
        if not 0 < se.layer_shrink <= 1 or not 0 < se.layer_ess < 1:
            raise InputError(
                "settings.search.layer_shrink in (0, 1] and layer_ess in (0, 1): out of range"
            )
        if e.steps < 0:
            raise InputError("settings.estimator.steps: must be at least 0")
        for name in ("step_variance", "keypoint_step_variance"):
            if len(getattr(d, name)) != 3 or min(getattr(d, name)) <= 0:
                raise InputError(f"settings.dynamics.{name}: must hold three positive variances")
        whole = [
            ("regions", "samples_along"),
            ("regions", "samples_across"),
            ("regions", "patch_samples"),
            ("regions", "template_samples"),
            ("histogram", "bins"),
        ]
        for component, name in whole:
            if getattr(getattr(self, component), name) < 1:
                raise InputError(f"settings.{component}.{name}: must be at least 1")
        if self.block_size < 1:
            raise InputError("settings.block_size: must be at least 1")
        if d.ar_history < 4:
            raise InputError("settings.dynamics.ar_history: must be at least 4 frames")
        terms = tuple(_check_term(Term(*t)) for t in lk.terms)
        names = [t.name for t in terms]
        if len(set(names)) != len(names):
            raise InputError("settings.likelihood.terms: term names must be unique")
        regions = {t.name: t.region for t in terms}
        for t in terms:
            where = f"settings.likelihood.terms: {t.name}'s reference {t.reference!r}"
            if t.reference and t.reference not in names:
                raise InputError(f"{where} is no term")
            if regions.get(t.reference) in PRIOR_REGIONS + KEYPOINT_REGIONS:
                raise InputError(f"{where} scores no image region (a prior or a keypoint)")
        return self._replace(
            dynamics=d._replace(
                step_variance=tuple(float(v) for v in d.step_variance),
                keypoint_step_variance=tuple(float(v) for v in d.keypoint_step_variance),
            ),
            likelihood=lk._replace(terms=terms),
            recovery=Recovery(*rc),
        )

    def static(self) -> Settings:
        """These settings with the traced fields at their defaults: the compiled program's key."""
        out = self
        for component, field in TRACED.values():
            default = getattr(getattr(_DEFAULTS, component), field)
            out = out._replace(**{component: getattr(out, component)._replace(**{field: default})})
        return out

    def traced(self) -> dict[str, float]:
        """The traced fields' values, for the scene's arrays, by their names in `TRACED`."""
        return {
            name: float(getattr(getattr(self, component), field))
            for name, (component, field) in TRACED.items()
        }


_DEFAULTS = _Components()


def _is_component(key: str, value: Any) -> bool:
    """Whether `key=value` sets a whole component (not a field of the same flat name, such
    as `histogram="soft"` or `proposal="fixed"`)."""
    if key == "block_size":
        return True
    kind = COMPONENTS.get(key)
    return kind is not None and isinstance(value, tuple) and not isinstance(value, str)


def _one_of(name: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise InputError(f"settings.{name}: must be one of {', '.join(choices)}, got {value!r}")


def _check_term(term: Term) -> Term:
    where = f"settings.likelihood.terms: {term.name!r}"
    if term.region not in REGION_JOINTS:
        raise InputError(f"{where}: unknown region {term.region!r}")
    joints, factors = tuple(int(j) for j in term.joints), tuple(int(j) for j in term.factors)
    if len(joints) != REGION_JOINTS[term.region]:
        raise InputError(f"{where}: region {term.region} takes {REGION_JOINTS[term.region]} joints")
    if not factors or not all(0 <= j <= WRIST for j in joints + factors):
        raise InputError(f"{where}: joints and factors must be arm joints 0, 1, 2")
    if term.kind not in TERM_KINDS:
        raise InputError(f"{where}: kind must be one of {', '.join(TERM_KINDS)}")
    if term.region in PRIOR_REGIONS and (term.kind != "penalty" or term.reference):
        raise InputError(f"{where}: a prior ({term.region}) is a penalty with no reference")
    if (term.region in KEYPOINT_REGIONS) != (term.kind == "density") or (
        term.kind == "density" and term.reference
    ):
        raise InputError(f"{where}: a keypoint term is a density with no reference, and only it")
    if not float(term.weight) >= 0:
        raise InputError(f"{where}: weight must be at least 0")
    if (
        isinstance(term.max_views, bool)
        or not isinstance(term.max_views, int)
        or term.max_views < 0
    ):
        raise InputError(f"{where}: max_views must be a whole number, 0 for any number of views")
    return term._replace(joints=joints, factors=factors, weight=float(term.weight))
