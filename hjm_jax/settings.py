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
# Region samplers (`hjm_jax.arm.regions`) and how many arm joints each is drawn from.
REGION_JOINTS = {"patch": 1, "limb": 2}

# Arm joints, in SPEC's order: the seed's j0, j1, j2.
SHOULDER, ELBOW, WRIST = 0, 1, 2


class Term(NamedTuple):
    """One likelihood term: a region of the image compared with a reference from frame 0.

    Attributes:
        name: unique within the table.
        region: the sampler, a key of `REGION_JOINTS`: "patch" (a square around one joint)
            or "limb" (the rectangle between two joints).
        joints: the arm joints the region is drawn from (one for a patch, two for a limb).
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
    # Appearance: regions and colour histograms.
    arm_height: float = 10.0  # the seed's ArmHeight, px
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
    terms: tuple[Term, ...] = SEED_TERMS
    likelihood_scale: float = 20.0  # traced
    # Resampling.
    resampler: str = "systematic"
    resample_threshold: float = 1.0  # resample when ESS < threshold * N (1.0: every frame)
    # Estimates are weighted means, eq. (10); put back on the bone-length sphere when True.
    project_estimate: bool = True
    # A joint is flagged lost when its best particle's similarity is below this (traced). A
    # lost joint keeps its prediction and, after a few lost frames, widens its proposal.
    lost_similarity: float = 0.3
    recovery: Recovery = Recovery()
    # The naive filter scores its N^K whole-arm particles in blocks of this many.
    block_size: int = 4096

    def validate(self) -> Settings:
        """Raise InputError for a setting outside its domain; return it hashable (tuples)."""
        _one_of("resampler", self.resampler, RESAMPLERS)
        _one_of("velocity", self.velocity, VELOCITY_MODELS)
        _one_of("interpolation", self.interpolation, INTERPOLATIONS)
        _one_of("histogram", self.histogram, HISTOGRAMS)
        if len(self.sigma) != 3 or min(self.sigma) <= 0:
            raise InputError("settings.sigma: must hold three positive variances")
        for name in ("samples_along", "samples_across", "patch_samples", "bins", "block_size"):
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
        for t in terms:
            if t.reference and t.reference not in names:
                raise InputError(f"settings.terms: {t.name}'s reference {t.reference!r} is no term")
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
    if not float(term.weight) >= 0:
        raise InputError(f"{where}: weight must be at least 0")
    return term._replace(joints=joints, factors=factors, weight=float(term.weight))
