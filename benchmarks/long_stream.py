"""A long in-memory stream for memory benchmarks: a short render, looped, never materialised."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

import hjm_jax as hjm
from hjm_jax.data.sequence import FrameSource
from hjm_jax.scenes.motions import built_in
from hjm_jax.scenes.render import Look, complete_body, procedural_background, render_view
from hjm_jax.scenes.synth import place_cameras


class LoopingFrames(FrameSource):
    """`num_frames` frames served by looping a short clip (held once in memory)."""

    def __init__(self, clip: np.ndarray, num_frames: int):
        self.clip, self._count, self.name = clip, num_frames, "looping stream"

    @property
    def num_frames(self) -> int:
        return self._count

    @property
    def shape(self) -> tuple[int, int]:
        return self.clip.shape[1], self.clip.shape[2]

    def iter_raw(self) -> Iterator[np.ndarray]:
        # Play forwards then backwards, so the loop has no jump.
        period = 2 * len(self.clip) - 2
        for t in range(self._count):
            k = t % period
            yield self.clip[k if k < len(self.clip) else period - k]


def looping_sequence(num_frames: int, clip_frames: int = 60, seed: int = 0) -> hjm.Sequence:
    """A sequence of `num_frames` frames looping a rendered `gesture` clip (no truth)."""
    rng = np.random.default_rng(seed)
    points = complete_body(built_in("gesture", clip_frames, 60.0, seed))
    cam = place_cameras(np.concatenate(list(points.values())), 1, rng)[0]
    clip = render_view(
        cam, points, background=procedural_background(480, 640, rng), look=Look.random(rng), rng=rng
    )
    init = np.stack([points[k][0] for k in ("right_shoulder", "right_elbow", "right_wrist")])
    return hjm.Sequence([LoopingFrames(clip, num_frames)], [cam], init)
