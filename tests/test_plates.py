"""Background plates: the median against a loop, a rendered recording's plate against the
background it was rendered on, a moved camera refused, and the foreground term."""

import warnings

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import scaled_camera, swing_motion

import hjm_jax as hjm
from hjm_jax.arm import projection
from hjm_jax.arm.regions import Geometry, depths
from hjm_jax.arm.terms import Evidence, plate_scores
from hjm_jax.data import plates
from hjm_jax.data.calibration import project_points
from hjm_jax.errors import HJMWarning
from hjm_jax.settings import DEFAULT_TERMS, TERMS, Likelihood, Regions


def test_median_against_a_loop():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (7, 5, 4, 3), dtype=np.uint8)
    want = np.zeros((5, 4, 3), np.uint8)
    for y in range(5):
        for x in range(4):
            for c in range(3):
                want[y, x, c] = sorted(frames[:, y, x, c])[3]
    np.testing.assert_array_equal(plates.median_plate(frames), want)
    assert list(plates.sample_indices(100, 5)) == [0, 25, 50, 74, 99]
    assert list(plates.sample_indices(3, 25)) == [0, 1, 2]


def test_pack_matches_the_frames():
    """A packed plate reads back as the frames' packing does (R, G, B bytes, then A)."""
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    packed = plates.pack(rgb)
    assert packed.dtype == np.uint32 and packed.shape == (2, 3)
    back = packed[..., None].view(np.uint8).reshape(2, 3, 4)
    np.testing.assert_array_equal(back[..., :3], rgb)
    assert np.all(back[..., 3] == 255)


@pytest.fixture(scope="module")
def swing():
    """A rendered swing (48 frames) and the background it was rendered on."""
    from hjm_jax.scenes.render import Look, complete_body, procedural_background, render_view

    rng = np.random.default_rng(0)
    truth = swing_motion(48, seed=0)
    cam = scaled_camera(0.5)
    body = complete_body(
        {"right_shoulder": truth[:, 0], "right_elbow": truth[:, 1], "right_wrist": truth[:, 2]}
    )
    w, h = cam.size
    background = procedural_background(h, w, rng)
    frames = render_view(cam, body, background=background, look=Look.random(rng), rng=rng)
    return frames, cam, truth, background


def test_plate_is_the_background(swing):
    """A static camera's plate is the median of frames spread over the recording (read
    through the sequence as a track reads it); it is the scene behind the arm: most pixels
    as in any one frame, but not the arm where the arm passes."""
    frames, cam, truth, _ = swing
    seq = hjm.Sequence.from_arrays([frames], [cam], truth[0])
    found = plates.background_plates(seq)
    assert found.ok.tolist() == [True] and found.reasons == ("",)
    plate = found.images[0][: frames.shape[1], : frames.shape[2]]
    want = np.median(frames[plates.sample_indices(len(frames))], axis=0).round()
    np.testing.assert_array_equal(plate, want.astype(np.uint8))
    share = plates.moved_share(frames, plate)
    # Measured at most 0.018 (the arm's pixels, and noise); bound 0.1.
    assert share.max() < 0.1, share.max()
    # At the wrist's projection the frame is not the plate (measured: in every frame).
    uv = project_points(cam, truth[:, 2])[0]
    x, y = np.clip(uv.round().astype(int), 0, [frames.shape[2] - 1, frames.shape[1] - 1]).T
    apart = np.abs(frames[np.arange(len(frames)), y, x].astype(int) - plate[y, x].astype(int))
    assert np.mean(apart.max(-1) > plates.TOLERANCE) > 0.6


def test_a_moved_camera_has_no_plate(swing):
    """Frames shifted by 30 px from halfway on: the plate is refused, with the reason."""
    frames, cam, truth, _ = swing
    moved = frames.copy()
    moved[24:] = np.roll(frames[24:], 30, axis=2)
    found = plates.background_plates(hjm.Sequence.from_arrays([moved], [cam], truth[0]))
    assert found.ok.tolist() == [False]
    assert "camera moved" in found.reasons[0]
    assert not found.images.any()


def test_foreground_term(swing):
    """The term scores the true arm above the same arm moved into the background, and says
    nothing (0) in a view without a plate."""
    frames, cam, truth, _ = swing
    seq = hjm.Sequence.from_arrays([frames], [cam], truth[0])
    found = plates.background_plates(seq)
    packed = jnp.asarray(plates.pack(found.images))
    cams = projection.stack([cam])
    frame = jnp.asarray(plates.pack(frames[10:11]))
    regions, likelihood = Regions(), Likelihood()
    terms = (TERMS["upper_arm_foreground"], TERMS["forearm_foreground"])
    geometry = Geometry(jnp.full((1, 2), 8.0), depths(cams, jnp.asarray(truth[0], jnp.float32)))

    def score(pose, ok=True):
        ev = Evidence(frame, cams, None, None, geometry, None, packed, jnp.asarray([ok]))
        return np.asarray(
            plate_scores(likelihood, regions, ev, terms, jnp.asarray(pose, jnp.float32))
        )

    true = score(truth[10])
    away = score(truth[10] + np.array([250.0, 150.0, 0.0]))
    # Measured: upper arm 0.65, forearm 0.93 at the truth, 0.14 and 0.21 moved; bounds 0.5
    # and half the truth's.
    assert np.all(true > 0.5) and np.all(away < 0.5 * true), (true, away)
    assert not score(truth[10], ok=False).any()


def test_tracking_with_plates_warns_for_a_moved_camera(swing):
    """With the foreground terms a track runs from the plate; a moved camera's view warns in
    one line and tracks without it."""
    frames, cam, truth, _ = swing
    settings = hjm.Settings().replace(
        terms=DEFAULT_TERMS + (TERMS["upper_arm_foreground"], TERMS["forearm_foreground"])
    )
    seq = hjm.Sequence.from_arrays([frames[:24]], [cam], truth[0], truth=truth[:24])
    track = hjm.track(seq, particles=50, settings=settings)
    err = np.linalg.norm(track.joints - truth[:24], axis=-1)[1:].mean()
    still = np.linalg.norm(truth[:1] - truth[:24], axis=-1)[1:].mean()
    assert err < 0.5 * still, (err, still)
    moved = frames[:24].copy()
    moved[12:] = np.roll(moved[12:], 30, axis=2)
    seq = hjm.Sequence.from_arrays([moved], [cam], truth[0])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        hjm.track(seq, particles=50, settings=settings)
    said = [str(w.message) for w in caught if issubclass(w.category, HJMWarning)]
    assert len(said) == 1 and "view 0: no background plate: the camera moved" in said[0]


def test_command_line_warns_in_one_line(swing, tmp_path, capsys):
    """`hjm track` with the foreground terms in a settings file, on a camera that moved:
    the track is written, and stderr says why there is no plate, in one line."""
    from test_io import make_folder

    from hjm_jax.app.cli import main

    frames, cam, truth, _ = swing
    moved = frames[:16].copy()
    moved[8:] = np.roll(moved[8:], 30, axis=2)
    folder = make_folder(tmp_path / "seq", moved, cam, truth[:16])
    names = [t.name for t in DEFAULT_TERMS] + ["upper_arm_foreground", "forearm_foreground"]
    config = tmp_path / "settings.toml"
    config.write_text("[likelihood]\nterms = [" + ", ".join(f'"{n}"' for n in names) + "]\n")
    out = tmp_path / "t.csv"
    argv = ["track", str(folder), "--out", str(out), "--particles", "30", "--config", str(config)]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert out.exists()
    assert err.count("\n") == 1 and err.startswith("hjm: warning: view 0: no background plate")
