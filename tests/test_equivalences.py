"""What must not change a track: how frames are chunked, and whether the sequence is tracked
alone or in a batch; for the naive filter, a tracked shoulder, several views of mixed
sizes, and frames decoded from a video file through the reused chunk buffers."""

import numpy as np
import pytest
from helpers import rendered_sequence, rendered_views, scale_camera
from test_io import make_folder

import hjm_jax as hjm
from hjm_jax.data.opencv import cv2


def _half(frames, cam):
    """The view at half resolution (another frame size in the same sequence)."""
    small = np.stack(
        [cv2.resize(f, (f.shape[1] // 2, f.shape[0] // 2), cv2.INTER_AREA) for f in frames]
    )
    return small, scale_camera(cam, 0.5)


@pytest.fixture(scope="module")
def cases(tmp_path_factory):
    frames, cam, truth = rendered_sequence(30, seed=3)
    root = tmp_path_factory.mktemp("eq")
    video = make_folder(root / "v", frames, cam, truth, kind="video")
    # a shorter copy of the video file: its first 17 frames, encoded as a file of its own
    shorter_video = make_folder(root / "s", frames[:17], cam, truth[:17], kind="video")
    views, cams, vtruth = rendered_views(30, 2, 3)
    views[1], cams[1] = _half(views[1], cams[1])
    return {
        "naive, shoulder fixed": (
            hjm.Sequence.from_arrays(frames, cam, truth[0], truth),
            dict(method="naive", root="fixed", particles=12),
        ),
        "hjm, shoulder tracked, video file": (
            hjm.load_sequence(video),
            dict(method="hjm", root="tracked", particles=40),
            hjm.load_sequence(shorter_video),
        ),
        "hjm, three views of two sizes": (
            hjm.Sequence.from_arrays(views, cams, vtruth[0], vtruth),
            dict(method="hjm", root="tracked", particles=30),
        ),
    }


@pytest.mark.exact
@pytest.mark.parametrize(
    "name",
    ["naive, shoulder fixed", "hjm, shoulder tracked, video file", "hjm, three views of two sizes"],
)
def test_chunking_and_batching_change_nothing(cases, name):
    seq, opts, *shorter = cases[name]
    whole = hjm.track(seq, chunk_size=16, seed=5, **opts)
    assert np.abs(np.diff(whole.joints[:, 2], axis=0)).max() > 0  # it tracked something
    chunked = hjm.track(seq, chunk_size=7, seed=5, **opts)
    np.testing.assert_array_equal(chunked.joints, whole.joints)
    np.testing.assert_array_equal(chunked.info["ess"], whole.info["ess"])
    # in a batch beside a shorter copy of itself, cut into other chunks
    if shorter:
        shorter = shorter[0]
    else:
        frames = [v.frames[:17] for v in seq.views]
        shorter = hjm.Sequence.from_arrays(frames, seq.cameras, seq.init, seq.truth[:17])
    assert shorter.num_frames == 17 < seq.num_frames
    batch = hjm.track_batch([shorter, seq], chunk_size=16, seed=5, batch_size=2, **opts)
    np.testing.assert_array_equal(batch[1].joints, whole.joints)
    np.testing.assert_array_equal(
        batch[0].joints, hjm.track(shorter, chunk_size=16, seed=5, **opts).joints
    )


@pytest.mark.exact
def test_the_naive_filters_blocked_likelihood_equals_the_unblocked(cases):
    """N^K = 144 whole-arm particles scored in blocks of 50 (`lax.map`, a remainder block
    included) or all at once: the same track, bit for bit."""
    seq, opts, *_ = cases["naive, shoulder fixed"]
    assert opts["particles"] ** 2 > 50
    whole = hjm.track(seq, chunk_size=16, seed=5, **opts)
    blocked = hjm.track(seq, chunk_size=16, seed=5, settings=hjm.Settings(block_size=50), **opts)
    np.testing.assert_array_equal(blocked.joints, whole.joints)
