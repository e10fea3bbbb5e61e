"""One settings object for the filters: every knob, with the seed's values as defaults.

`Settings` is a hashable NamedTuple, so it is passed to jitted code as a static argument:
changing a field compiles a new program, changing the data (frames, cameras, poses) does not.
Later likelihood terms, annealing layers and view weights are added here as fields, so the
filters keep one code path.
"""

from __future__ import annotations

from typing import NamedTuple

RESAMPLERS = ("systematic", "stratified", "multinomial")
VELOCITY_MODELS = ("ar2", "constant", "none")
INTERPOLATIONS = ("bilinear", "nearest")
HISTOGRAMS = ("hard", "soft")


class Settings(NamedTuple):
    """Static settings of the HJM and naive filters.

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
    # Appearance: limb rectangle and colour histogram.
    arm_height: float = 10.0  # the seed's ArmHeight, px
    samples_along: int = 12
    samples_across: int = 4
    patch_size: float = 12.0  # side of the square around a tracked shoulder's projection, px
    patch_samples: int = 6  # per side of that square
    bins: int = 8  # per colour channel; the histogram has bins**3 cells
    bandwidth: float = 0.5  # soft-histogram kernel std, in bins
    histogram: str = "hard"  # used to weight particles; gradients always use the soft one
    interpolation: str = "nearest"  # for weighting; the soft histogram path samples bilinearly
    # Likelihood: log p(z | x) = -likelihood_scale * sum over terms (1 - Bhattacharyya).
    likelihood_scale: float = 20.0
    patch_weight: float = 1.0  # weight of the shoulder's own patch term
    # Resampling.
    resampler: str = "systematic"
    resample_threshold: float = 1.0  # resample when ESS < threshold * N (1.0: every frame)
    # Estimates are weighted means, eq. (10); put back on the bone-length sphere when True.
    project_estimate: bool = True
    # A frame is flagged lost when the best particle's similarity is below this. A lost joint
    # keeps its prediction; after `lost_frames` lost frames in a row its proposal noise grows
    # by `spread_growth` per frame up to `max_spread` times normal, and once found shrinks
    # by `spread_decay` per frame back to normal.
    lost_similarity: float = 0.3
    lost_frames: int = 3
    spread_growth: float = 1.5
    max_spread: float = 6.0
    spread_decay: float = 0.7
    # The naive filter scores its N^K whole-arm particles in blocks of this many.
    block_size: int = 4096

    def validate(self) -> Settings:
        """Raise ValueError for a setting outside its domain; return it hashable (tuples)."""
        if self.resampler not in RESAMPLERS:
            raise ValueError(f"resampler must be one of {RESAMPLERS}, got {self.resampler!r}")
        if self.velocity not in VELOCITY_MODELS:
            raise ValueError(f"velocity must be one of {VELOCITY_MODELS}, got {self.velocity!r}")
        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(f"interpolation must be one of {INTERPOLATIONS}")
        if self.histogram not in HISTOGRAMS:
            raise ValueError(f"histogram must be one of {HISTOGRAMS}")
        if len(self.sigma) != 3 or min(self.sigma) <= 0:
            raise ValueError("sigma must hold three positive variances")
        for name in ("samples_along", "samples_across", "patch_samples", "bins", "block_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1")
        if self.ar_history < 4:
            raise ValueError("ar_history must be at least 4 frames")
        return self._replace(sigma=tuple(float(v) for v in self.sigma))

    @property
    def num_bins(self) -> int:
        return self.bins**3
