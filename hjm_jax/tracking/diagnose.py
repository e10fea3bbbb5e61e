"""The likelihood's own view of given poses: every term's score, frame by frame.

Scoring the true pose beside the tracker's estimate tells the two failures apart: where the
truth scores lower than the estimate the likelihood is wrong (the search found what it asked
for); where it scores higher the search is (the particles were not there).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from hjm_jax.arm import terms
from hjm_jax.arm.projection import on_device, stack
from hjm_jax.arm.scene import scoring
from hjm_jax.data.sequence import Sequence
from hjm_jax.errors import InputError
from hjm_jax.settings import Settings
from hjm_jax.tracking import programs
from hjm_jax.tracking.options import resolve
from hjm_jax.tracking.stream import background_plates


@functools.partial(jax.jit, static_argnames=("settings", "chain"))
def _frame_scores(frame, poses, scene, *, settings, chain):
    score_with = scoring(settings, chain, views=scene.cameras.R.shape[0])
    which = tuple(range(len(score_with.table.terms)))
    evidence = terms.Evidence(
        frame,
        scene.cameras,
        scene.references,
        scene.templates,
        scene.geometry,
        plates=scene.plates,
        plate_ok=scene.plate_ok,
    )

    def one(pose):
        return terms.term_scores(score_with, which, evidence, pose, scene.view_weights)

    return jax.vmap(one)(poses)


def term_scores(
    seq: Sequence,
    poses: dict[str, np.ndarray],
    settings: Settings | None = None,
    root: str = "tracked",
) -> tuple[tuple[str, ...], dict[str, np.ndarray]]:
    """Each term's score (its similarity summed over views, or a penalty) at every frame of
    each named pose sequence (T, 3, 3) mm, with references from frame 0 and `seq.init`, as
    the filter computes them. Views are summed by
    the sequence's view weights, before the filter's visibility weighting and penalty gates;
    the shoulder template is frame 0's (with one view the filter's follows a travelling
    body: `Appearance.template_drift`).
    Returns (term names, {name: (T, terms)})."""
    if seq.arm == "both":
        raise InputError(
            "term_scores: scores one arm; load the sequence with arm 'right' or 'left'"
        )
    options = resolve(200, "hjm", root, 0, settings, views=seq.num_views)
    settings, chain = options.settings.static(), options.chain
    names = list(poses)
    arr = np.stack([np.asarray(poses[n], np.float32) for n in names])
    if arr.ndim != 4 or arr.shape[1:] != (seq.num_frames, 3, 3):
        raise InputError(f"poses: each must be ({seq.num_frames}, 3, 3), got {list(arr.shape)}")
    cams = stack(seq.cameras)
    chunks = seq.packed_chunks(1)
    _, first = next(chunks)
    # The tracker's own start program: the poses are scored against the very scene (the
    # references, widths and gates of frame 0) a track of this sequence uses.
    scene, _ = programs.start_jit(
        jnp.asarray(first[0]),
        cams,
        on_device(seq.init),
        on_device(seq.view_weights),
        options.settings.traced(),
        background_plates(seq, options),
        static=programs.Static(settings, options.method, chain, options.particles),
    )
    out = []
    for t, (_, frame) in enumerate([(1, first), *chunks]):
        scores = _frame_scores(
            jnp.asarray(frame[0]), arr[:, t], scene, settings=settings, chain=chain
        )
        out.append(np.asarray(scores))
    scores = np.stack(out, axis=1)
    table = scoring(settings, chain, views=seq.num_views).table
    return tuple(t.name for t in table.terms), {n: scores[i] for i, n in enumerate(names)}
