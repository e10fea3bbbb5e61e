"""Track-loss recovery's settings: what the filters do with a joint flagged lost.

NumPy-free and JAX-free, so the settings (and the command line's checks) can name it before
JAX is imported; the schedule itself is `hjm_jax.filters.base.update_spread`.
"""

from __future__ import annotations

from typing import NamedTuple


class Recovery(NamedTuple):
    """Track-loss recovery: a joint is lost when the similarity of the particle its weights
    prefer is below `lost_similarity` (traced); a lost joint keeps its prediction, and after
    `after` lost frames in a row its proposal noise grows by `growth` per frame, up to
    `max_spread` times normal; once found again it shrinks by `decay` per frame back to
    normal."""

    after: int = 3
    growth: float = 1.5
    max_spread: float = 6.0
    decay: float = 0.7
    lost_similarity: float = 0.3
