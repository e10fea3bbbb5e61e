"""One settings object for the filters: every knob, with the seed's values as defaults.

`Settings` is a hashable NamedTuple. Most fields shape the compiled program (sample counts,
histogram kind, the table of likelihood terms) and are static; the few in `TRACED` are
plain numbers the program reads from the scene's arrays, so sequences that differ only in
them share one compiled program and one batch.

The likelihood is a table of `Term`s: each names the region it samples, the arm joints the
region is drawn between, the tracked joints whose factor it enters, its weight, and whether it
is a similarity (higher is better) or a penalty. The HJM filter's per-joint factors and the
naive filter's whole-chain likelihood are both folds over this one table.

NumPy-free and JAX-free: the command line validates settings before JAX is imported.
"""

from __future__ import annotations

from typing import Any, NamedTuple

from hjm_jax.errors import InputError

RESAMPLERS = ("systematic", "stratified", "multinomial")
VELOCITY_MODELS = ("ar2", "constant", "none")
INTERPOLATIONS = ("bilinear", "nearest")
HISTOGRAMS = ("hard", "soft")
TERM_KINDS = ("similarity", "penalty")
ESTIMATORS = ("mode", "mean")
VIEW_WEIGHTINGS = ("none", "visibility")
PROPOSALS = ("fixed", "motion")
# Region samplers and priors (`hjm_jax.arm.likelihood`) and how many arm joints each reads.
REGION_JOINTS = {
    "patch": 1,
    "limb": 2,
    "disc": 1,
    "beyond": 2,
    "template": 1,
    "edges": 2,
    "flexion": 3,
}
PRIOR_REGIONS = ("flexion",)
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
    """

    name: str
    region: str
    joints: tuple[int, ...]
    factors: tuple[int, ...]
    weight: float = 1.0
    kind: str = "similarity"
    reference: str = ""


# The seed's likelihood: the limb rectangles' colour histograms (upper arm for the elbow,
# forearm for the wrist), plus, for a tracked shoulder, a patch around it and the upper arm to
# the elbow it carries.
SEED_TERMS = (
    Term("shoulder_patch", "patch", (SHOULDER,), factors=(SHOULDER,)),
    Term("upper_arm", "limb", (SHOULDER, ELBOW), factors=(SHOULDER, ELBOW)),
    Term("forearm", "limb", (ELBOW, WRIST), factors=(WRIST,)),
)

# Every built-in term by name: the seed's, and the additions for real footage. Each is
# switchable (leave it out of `Settings.terms`); weights and factors were set by measurement
# (benchmarks/ablation.py, README). The forearm enters the elbow's factor too: an elbow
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
        # true wrist too (gated by frame 0, `Settings.penalty_gate`, but not to nothing), and
        # at 0.5 it outweighed the hand disc there (measured over weights 0-0.5: README).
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
        # shading at its sides) still can. In the defaults: with three views the elbow's
        # error fell from 21 to 18 mm on the tuning material and from 34 to 21 mm on
        # sequences rendered after the choice; with one view the same within the spread.
        Term("upper_arm_edges", "edges", (SHOULDER, ELBOW), factors=(SHOULDER, ELBOW), weight=0.5),
        # The region past the elbow along the upper arm must not look like the upper arm:
        # where the forearm folds back over the upper arm (a boxer's guard, a hand raised to
        # the face) an elbow placed halfway along the fold scores its limbs and disc as well
        # as the true one, but the sleeve continues beyond it. Gated by frame 0 as the
        # forearm's (a straight arm's forearm continues the sleeve). In the defaults: one
        # view, tracker seeds 0-5, elbow / wrist 8.4 / 9.5 -> 7.4 / 9.3 px on the tuning
        # material (runs above 10 px 87 -> 71 of 216), 13.1 / 14.3 -> 11.6 / 13.2 px on
        # sequences not tuned on; three views there 19.8 / 18.6 -> 18.1 / 17.7 mm.
        Term(
            "upper_arm_beyond",
            "beyond",
            (SHOULDER, ELBOW),
            factors=(ELBOW,),
            weight=0.25,
            kind="penalty",
            reference="upper_arm",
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
    )
)


class Recovery(NamedTuple):
    """Track-loss recovery: after `after` lost frames in a row the proposal noise grows by
    `growth` per frame, up to `max_spread` times normal; once the joint is found again it
    shrinks by `decay` per frame back to normal."""

    after: int = 3
    growth: float = 1.5
    max_spread: float = 6.0
    decay: float = 0.7


class Settings(NamedTuple):
    """Settings of the HJM and naive filters.

    Lengths in mm, variances in mm² per frame, image sizes in pixels.
    """

    # Dynamics, eq. (8): x_t = x_{t-1} + v_t, v_t ~ N(mu, diag(sigma)).
    sigma: tuple[float, float, float] = (40.0, 40.0, 40.0)
    # A tracked shoulder moves by a proposal shaped in the first camera's frame: wide across
    # the image, narrow along the viewing ray, where one view sees almost nothing.
    root_sigma_across: float = 40.0
    root_sigma_along: float = 4.0
    # The proposal's shape: "fixed" is eq. (8)'s noise (`sigma`, and the shoulder's across /
    # along); "motion" adds, per joint and frame, the velocity model's recent residuals
    # (`motion_gain` times their running covariance) and a spread along the predicted
    # velocity (`motion_along` of its speed, as std), the added part's component along the
    # first view's ray scaled by `motion_depth` with one view (it sees little of depth;
    # several views see every direction); std at most `motion_max` mm per axis.
    proposal: str = "motion"
    motion_gain: float = 1.0
    motion_along: float = 0.3
    motion_depth: float = 0.3
    motion_max: float = 60.0
    # Velocity model, eqs. (11)-(12).
    velocity: str = "ar2"
    ar_history: int = 32  # frames of relative-velocity history the AR(2) fit uses
    ar_ridge: float = 0.1  # ridge towards constant velocity, relative to the data's scale
    ar_max_root: float = 0.98  # the AR(2) recursion's roots are kept within this modulus
    max_speed: float = 80.0  # mm per frame: the predicted velocity is clipped to this norm
    # With one view: gain on the predicted relative velocity along its optical axis. One view
    # barely sees depth, so a depth velocity read off past estimates is mostly their drift,
    # and extrapolating it makes the drift run away. Several views see depth: gain 1 there.
    depth_velocity_gain: float = 0.0
    # Appearance: regions and colour histograms. Regions are sized by each limb's apparent
    # width: read off frame 0 per view (`measure_width`), else the seed's ArmHeight; it then
    # follows the limb's depth (z0 / z) with several views (`width_with_depth_views`: they
    # see depth, and a body walking towards a camera grows in it; one view's depth is its
    # weakest guess, docs/records).
    arm_height: float = 10.0  # the seed's ArmHeight, px
    measure_width: bool = True
    width_edge: float = 0.5  # a strip stops being the limb below this similarity to its axis
    width_with_depth_views: bool = True
    limb_fill: float = 0.7  # the limb rectangle's height over the limb's width
    disc_scale: float = 0.6  # a disc's radius over its limb's width
    beyond: float = 1.5  # length of the region beyond a limb's end, in widths
    max_flexion: float = 155.0  # degrees: the elbow's human range ends here (the prior)
    # Spatial templates (region "template"): side in limb widths, samples per side, and the
    # colour difference (grey levels) at which a sample matches exp(-1/2).
    template_scale: float = 4.0
    template_samples: int = 8
    template_sigma: float = 30.0
    # Appearance drift: references blended towards the estimate's regions at this rate per
    # frame where they still match (similarity >= drift_gate) and nothing is lost; 0: off.
    drift: float = 0.02
    drift_gate: float = 0.7
    # Templates that follow a travelling body: seen from an angle that changes as the body
    # crosses the view, the torso behind the shoulder slides against it by parallax, so a
    # frame-0 template holds the shoulder back. The template's colours at the estimate are
    # blended in at `template_drift` per template side the shoulder travels (a standing
    # body keeps frame 0's), where it still matches (similarity >= `template_gate`).
    template_drift: float = 2.5
    template_gate: float = 0.3
    edge_offset: float = 0.25  # region "edges": contrast measured this many widths either side
    samples_along: int = 12
    samples_across: int = 4
    patch_size: float = 12.0  # side of the square around a joint's projection, px
    patch_samples: int = 6  # per side of that square
    bins: int = 8  # per colour channel; the histogram has bins**3 cells
    bandwidth: float = 0.5  # soft-histogram kernel std, in bins
    histogram: str = "hard"  # used to weight particles; gradients always use the soft one
    interpolation: str = "nearest"  # for weighting; the soft histogram path samples bilinearly
    # Likelihood: log p(z | x) = -likelihood_scale * (sum over similarity terms and views of
    # weight * (1 - similarity) + sum over penalty terms and views of weight * penalty).
    terms: tuple[Term, ...] = DEFAULT_TERMS
    # A penalty against an image reference counts in each view as far as it does not already
    # fire at frame 0's given pose (`arm.model.penalty_gates`): "beyond the wrist is not the
    # forearm" is false of a bare forearm, whose hand looks like it, and held the wrist half
    # a hand too far out (measured: three views, wrist 33 -> 24 mm).
    penalty_gate: bool = True
    likelihood_scale: float = 20.0  # traced
    # Annealed layers per joint and frame (the HJM filter; 1 is the seed's single layer):
    # re-weight by a softened likelihood (ESS kept at `layer_ess` N), resample, perturb with
    # noise shrunk by `layer_shrink` per layer; the last layer weights by the likelihood.
    layers: int = 1
    layer_shrink: float = 0.5
    layer_ess: float = 0.5
    # Image-driven proposals (ICONDENSATION): a share of the particles of the joint that
    # `image_term` ends at (the hand disc's: the wrist) drawn where the first view's image
    # looks like that term's reference, over a grid of `image_grid`^2 cells the joint can
    # reach, cells weighted exp(image_sharpness * back-projection); weights corrected by
    # prior / proposal. 0 turns it off.
    image_fraction: float = 0.0  # measured: with the motion-shaped proposal it did not pay
    image_term: str = "hand_disc"
    image_grid: int = 16
    image_sharpness: float = 20.0
    # Wide draws, with several views: the elbow's and the wrist's dynamics are a mixture, a
    # share `wide_fraction` of the particles drawn `wide_sigma` mm per axis around the
    # prediction (heavy tails: a punch from rest moves the wrist 50-130 mm in one frame,
    # which no velocity model predicts), drawn from that prior itself, so with no weight
    # correction. Not with one view, where wide draws find the arm's look-alikes and mirror
    # images in depth (measured: README).
    wide_fraction: float = 0.1
    wide_sigma: float = 60.0
    # Views weighted by what they see, per term and frame (constant over a frame's particles,
    # so no hypothesis gains by hiding from a view): "visibility" scales a view by the share
    # of the term's region inside it at the predicted pose, times for a limb how much of its
    # length it sees (end-on: little). The weights keep each term's total, so one view is
    # unchanged.
    view_weighting: str = "visibility"
    # Gradient refinement (optax): after a joint's estimate, `refine_steps` normalised
    # gradient steps of the soft-histogram log-likelihood of its factor (bilinear sampling),
    # the first `refine_rate` mm long, each `refine_decay` of the last, kept on the
    # bone-length sphere; the best point met is kept.
    refine_steps: int = 0
    refine_rate: float = 4.0
    refine_decay: float = 0.7
    # Resampling.
    resampler: str = "systematic"
    resample_threshold: float = 1.0  # resample when ESS < threshold * N (1.0: every frame)
    # A joint's estimate: "mode" climbs from the best particle to the cloud's dominant mode
    # (weighted mean shift, `mode_steps` steps of a Gaussian kernel `mode_bandwidth` mm), so
    # two depth branches are not averaged into a pose that is neither; "mean" is eq. (10).
    # Put back on the bone-length sphere when `project_estimate`.
    estimator: str = "mode"
    mode_bandwidth: float = 30.0
    mode_steps: int = 4
    project_estimate: bool = True
    # A joint is flagged lost when its best particle's similarity is below this (traced). A
    # lost joint keeps its prediction and, after a few lost frames, widens its proposal.
    lost_similarity: float = 0.3
    recovery: Recovery = Recovery()
    # The naive filter scores its N^K whole-arm particles in blocks of this many.
    block_size: int = 4096

    @staticmethod
    def paper(**changes: Any) -> Settings:
        """The seed paper's filter: its limb-histogram likelihood (ArmHeight-wide
        rectangles, no other term), the dynamics' proposal alone, one layer, the views
        summed, and the weighted-mean estimate, eq. (10)."""
        seed = dict(
            terms=SEED_TERMS,
            measure_width=False,
            width_with_depth_views=False,
            limb_fill=1.0,
            estimator="mean",
            image_fraction=0.0,
            wide_fraction=0.0,
            drift=0.0,
            view_weighting="none",
            proposal="fixed",
        )
        return Settings(**{**seed, **changes})

    def validate(self) -> Settings:
        """Raise InputError for a setting outside its domain; return it hashable (tuples)."""
        _one_of("resampler", self.resampler, RESAMPLERS)
        _one_of("velocity", self.velocity, VELOCITY_MODELS)
        _one_of("interpolation", self.interpolation, INTERPOLATIONS)
        _one_of("histogram", self.histogram, HISTOGRAMS)
        _one_of("estimator", self.estimator, ESTIMATORS)
        _one_of("view_weighting", self.view_weighting, VIEW_WEIGHTINGS)
        _one_of("proposal", self.proposal, PROPOSALS)
        if min(self.motion_gain, self.motion_along, self.motion_depth) < 0 or not (
            self.motion_max > 0
        ):
            raise InputError(
                "settings.motion_gain, motion_along and motion_depth must be at least 0, "
                "motion_max positive"
            )
        if self.refine_steps < 0:
            raise InputError("settings.refine_steps: must be at least 0")
        if not self.refine_rate > 0 or not 0 < self.refine_decay <= 1:
            raise InputError("settings.refine_rate must be positive, refine_decay in (0, 1]")
        for name in (
            "limb_fill",
            "disc_scale",
            "beyond",
            "mode_bandwidth",
            "template_scale",
            "template_sigma",
            "edge_offset",
        ):
            if not getattr(self, name) > 0:
                raise InputError(f"settings.{name}: must be positive")
        if not 0 < self.width_edge < 1:
            raise InputError("settings.width_edge: must be between 0 and 1")
        if not 0 <= self.image_fraction < 1:
            raise InputError("settings.image_fraction: must be in [0, 1)")
        if not 0 <= self.wide_fraction < 1 or not self.wide_sigma > 0:
            raise InputError("settings.wide_fraction must be in [0, 1), wide_sigma positive")
        if self.image_grid < 2 or not self.image_sharpness >= 0:
            raise InputError("settings.image_grid must be at least 2, image_sharpness >= 0")
        if not 0 <= self.drift < 1 or not 0 <= self.drift_gate <= 1:
            raise InputError("settings.drift must be in [0, 1), drift_gate in [0, 1]")
        if not self.template_drift >= 0 or not 0 <= self.template_gate <= 1:
            raise InputError("settings.template_drift must be >= 0, template_gate in [0, 1]")
        if self.layers < 1:
            raise InputError("settings.layers: must be at least 1")
        if not 0 < self.layer_shrink <= 1 or not 0 < self.layer_ess < 1:
            raise InputError(
                "settings.layer_shrink in (0, 1] and layer_ess in (0, 1): out of range"
            )
        if self.mode_steps < 0:
            raise InputError("settings.mode_steps: must be at least 0")
        if len(self.sigma) != 3 or min(self.sigma) <= 0:
            raise InputError("settings.sigma: must hold three positive variances")
        for name in (
            "samples_along",
            "samples_across",
            "patch_samples",
            "bins",
            "block_size",
            "template_samples",
        ):
            if getattr(self, name) < 1:
                raise InputError(f"settings.{name}: must be at least 1")
        if self.ar_history < 4:
            raise InputError("settings.ar_history: must be at least 4 frames")
        if not self.likelihood_scale > 0:
            raise InputError("settings.likelihood_scale: must be positive")
        terms = tuple(_check_term(Term(*t)) for t in self.terms)
        names = [t.name for t in terms]
        if len(set(names)) != len(names):
            raise InputError("settings.terms: term names must be unique")
        regions = {t.name: t.region for t in terms}
        for t in terms:
            if t.reference and t.reference not in names:
                raise InputError(f"settings.terms: {t.name}'s reference {t.reference!r} is no term")
            if regions.get(t.reference) in PRIOR_REGIONS:
                raise InputError(f"settings.terms: {t.name}'s reference {t.reference!r} is a prior")
        return self._replace(
            sigma=tuple(float(v) for v in self.sigma),
            terms=terms,
            recovery=Recovery(*self.recovery),
        )

    def static(self) -> Settings:
        """These settings with the traced fields at their defaults: the compiled program's key."""
        return self._replace(**{name: _DEFAULTS[name] for name in TRACED})

    def traced(self) -> dict[str, float]:
        """The traced fields' values, for the scene's arrays."""
        return {name: float(getattr(self, name)) for name in TRACED}

    @property
    def num_bins(self) -> int:
        return self.bins**3


# Fields the compiled program reads as data (from the scene), not as constants.
TRACED = ("likelihood_scale", "lost_similarity")
_DEFAULTS = Settings()._asdict()


def _one_of(name: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise InputError(f"settings.{name}: must be one of {', '.join(choices)}, got {value!r}")


def _check_term(term: Term) -> Term:
    where = f"settings.terms: {term.name!r}"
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
    if not float(term.weight) >= 0:
        raise InputError(f"{where}: weight must be at least 0")
    return term._replace(joints=joints, factors=factors, weight=float(term.weight))
