"""Keypoints as evidence: the files, the term's density against NumPy, the person picked, the
draws from detections, the simulated detector, and tracks that swaps, misses and a second
person do not pull."""

import dataclasses
import itertools
import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import program_events, rendered_sequence, swing_motion

import hjm_jax as hjm
from hjm_jax.app.dry_run import describe
from hjm_jax.arm import seeding
from hjm_jax.arm.kinematics import sphere_project
from hjm_jax.arm.projection import stack
from hjm_jax.arm.proposals import keypoint_mixture
from hjm_jax.arm.terms import keypoint_density, keypoint_misses, pick_person
from hjm_jax.data.calibration import camera_from_dict, project_points
from hjm_jax.data.keypoints import (
    MAX_PEOPLE,
    SKELETONS,
    read_keypoints_csv,
    read_openpose_folder,
    view_keypoints,
    write_keypoints_csv,
    write_openpose_folder,
)
from hjm_jax.errors import InputError
from hjm_jax.joints import joint_names
from hjm_jax.scenes import detector
from hjm_jax.scenes.render import complete_body
from hjm_jax.scenes.synth import look_at
from hjm_jax.settings import Proposal
from hjm_jax.tracking.options import resolve

LK = hjm.Settings().likelihood


def numpy_density(uv, det, std, swap, floor):
    """The keypoint term's per-view log density, written out in float64 with loops."""
    out = []
    for v in range(len(uv)):
        own, other = det[v, 0], det[v, 1]
        if own[2] <= 0:
            out.append(0.0)
            continue
        g = [
            np.exp(-np.sum((uv[v] - d[:2]) ** 2) / (2 * std[v] ** 2)) if d[2] > 0 else 0.0
            for d in (own, other)
        ]
        dens = (1 - swap) * g[0] + swap * g[1]
        out.append(own[2] * (np.log(dens + floor) - np.log(1 - swap + floor)))
    return np.array(out)


def test_density_matches_numpy_and_is_robust():
    """Random projections and detections (a quarter of either arm missed): the jitted
    density equals the NumPy loop to float32 rounding; a perfect hit scores 0; anything
    scores at least conf * log(floor / (1 - swap + floor)), however far the detection."""
    rng = np.random.default_rng(0)
    density = jax.jit(keypoint_density, static_argnums=0)
    for _ in range(20):
        v = 4
        uv = rng.uniform(0, 640, (v, 2))
        det = np.concatenate([rng.uniform(0, 640, (v, 2, 2)), rng.uniform(0.1, 1, (v, 2, 1))], -1)
        det[rng.random((v, 2)) < 0.25, 2] = 0.0
        det[0, 0, :2] = uv[0] + rng.normal(0, 5, 2)  # one near hit
        std = rng.uniform(3, 15, v)
        got = np.asarray(density(LK, *(jnp.asarray(a, jnp.float32) for a in (uv, det, std))))
        want = numpy_density(uv, det, std, LK.keypoint_swap, LK.keypoint_outlier)
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
        floor = det[:, 0, 2] * np.log(
            LK.keypoint_outlier / (1 - LK.keypoint_swap + LK.keypoint_outlier)
        )
        assert np.all(got >= floor - 1e-4) and np.all(got <= 1e-5)
    hit = np.array([[[100.0, 50.0, 1.0], [0.0, 0.0, 0.0]]])
    assert float(
        density(LK, jnp.asarray([[100.0, 50.0]]), jnp.asarray(hit), jnp.ones(1))[0]
    ) == pytest.approx(0.0, abs=1e-6)


def test_a_joint_misses_its_detections_only_beyond_the_floor_of_every_confident_one():
    """`keypoint_misses` against a NumPy loop over random projections and detections: a
    joint misses where some view has a detection of confidence >= `keypoint_lost_confidence`
    and in every such view both Gaussians (this arm's, the other's) have fallen below the
    outlier floor; nothing is missed without a confident detection."""
    rng = np.random.default_rng(1)
    density = jax.jit(keypoint_density, static_argnums=0)
    misses = jax.jit(keypoint_misses, static_argnums=0)
    swap, floor, min_conf = LK.keypoint_swap, LK.keypoint_outlier, LK.keypoint_lost_confidence
    seen = set()
    for _ in range(200):
        v = int(rng.integers(1, 4))
        uv = rng.uniform(0, 200, (v, 2))
        det = np.concatenate([rng.uniform(0, 200, (v, 2, 2)), rng.uniform(0, 1, (v, 2, 1))], -1)
        det[rng.random((v, 2)) < 0.2, 2] = 0.0
        near = rng.random(v) < 0.3
        det[near, 0, :2] = uv[near] + rng.normal(0, 10, (near.sum(), 2))
        std = rng.uniform(5, 20, v)
        dens = density(LK, *(jnp.asarray(a, jnp.float32) for a in (uv, det, std)))
        got = bool(misses(LK, dens, jnp.asarray(det[:, 0, 2], jnp.float32)))
        confident, hit = [], []
        for w in range(v):
            g = [
                np.exp(-np.sum((uv[w] - d[:2]) ** 2) / (2 * std[w] ** 2)) if d[2] > 0 else 0.0
                for d in det[w]
            ]
            if det[w, 0, 2] >= min_conf:
                confident.append(w)
                hit.append((1 - swap) * g[0] + swap * g[1] > floor)
        want = bool(confident) and not any(hit)
        assert got == want, (uv, det, std)
        seen.add(want)
    assert seen == {True, False}


def test_a_swapped_detection_still_explains_the_true_arm_better_than_nothing():
    """The file's arm labels swapped: this arm's slot holds the other arm, the other slot
    this one. The true position scores log(swap / (1 - swap)) above the floor of a
    hypothesis near neither; a hypothesis at the other arm scores 0 (what swaps cost is
    that prior, not the track)."""
    true, other = np.array([200.0, 100.0]), np.array([300.0, 100.0])
    det = jnp.asarray([[[*other, 1.0], [*true, 1.0]]], jnp.float32)
    d = lambda p: float(
        keypoint_density(LK, jnp.asarray([p], jnp.float32), det, jnp.full(1, 5.0))[0]
    )  # noqa: E731
    swap, floor = LK.keypoint_swap, LK.keypoint_outlier
    assert d(true) == pytest.approx(np.log((swap + floor) / (1 - swap + floor)), abs=1e-3)
    assert d([250.0, 300.0]) == pytest.approx(np.log(floor / (1 - swap + floor)), abs=1e-3)
    assert d(true) > d([250.0, 300.0]) + 2.0


def test_the_person_nearest_the_arm_is_picked_in_every_view():
    """Three people in two views (one with its arm labels swapped, one missing): each view
    picks the one whose arm, either label, lies nearest the pose's projection."""
    cam = camera_from_dict(
        {
            "width": 640,
            "height": 480,
            "K": [[800.0, 0, 320], [0, 800, 240], [0, 0, 1]],
            "dist": [0.0] * 5,
            "R": [[1.0, 0, 0], [0, 0, -1], [0, 1, 0]],
            "t": [0.0, 1300.0, 3500.0],
        }
    )
    cams = stack([cam, cam])
    pose = np.array([[-200.0, 0, 1400], [-250.0, 0, 1120], [-200.0, -50, 880]])
    uv, _ = project_points(cam, pose)
    kp = np.zeros((2, MAX_PEOPLE, 2, 3, 3), np.float32)
    far = uv + 120.0
    kp[:, 0, 0] = np.concatenate([far, np.ones((3, 1))], -1)  # someone else
    kp[0, 1, 1] = np.concatenate([uv + 2.0, np.ones((3, 1))], -1)  # the subject, labels swapped
    kp[1, 2, 0] = np.concatenate([uv - 3.0, np.ones((3, 1))], -1)  # the subject
    kp[1, 2, 0, 1, 2] = 0.0  # its elbow missed
    got = np.asarray(pick_person(cams, jnp.asarray(pose, jnp.float32), jnp.asarray(kp)))
    np.testing.assert_array_equal(got[0], kp[0, 1])
    np.testing.assert_array_equal(got[1], kp[1, 2])


def skewed_camera():
    """The SPEC camera's pose with skew and distortion, 640 x 480."""
    return camera_from_dict(
        {
            "width": 640,
            "height": 480,
            "K": [[700.0, 0.5, 320], [0, 705, 240], [0, 0, 1]],
            "dist": [0.05, -0.02, 0.0, 0.0, 0.0],
            "R": [[1.0, 0, 0], [0, 0, -1], [0, 1, 0]],
            "t": [0.0, 1300.0, 3500.0],
        }
    )


def test_draws_from_a_detection_lie_on_the_sphere_where_it_points():
    """Draws from a keypoint lie on the bone sphere and project around the detection with
    its std (the mean within 0.1 std, the radial rms within 10%, 4 000 draws); the density
    integrates to 1 over the sphere within 10% (Monte Carlo, 400 000 uniform points; rays
    that graze the sphere lose a little)."""
    cam = skewed_camera()
    one = jax.tree.map(lambda a: a[0], stack([cam]))
    centre, radius = np.array([-250.0, 0.0, 1120.0]), 250.0
    wrist = centre + radius * np.array([0.4, -0.8, -0.45]) / np.linalg.norm([0.4, -0.8, -0.45])
    det, _ = project_points(cam, wrist[None])
    std = jnp.float32(6.0)
    x = seeding.keypoint_draw(
        jax.random.PRNGKey(1),
        one,
        jnp.asarray(det[0], jnp.float32),
        std,
        jnp.asarray(centre, jnp.float32),
        jnp.float32(radius),
        4000,
    )
    x = np.asarray(x)
    assert np.allclose(np.linalg.norm(x - centre, axis=1), radius, atol=0.05)
    px, _ = project_points(cam, x)
    off = px - det[0]
    assert np.all(np.abs(off.mean(0)) < 0.1 * 6.0 + 0.3)
    assert np.sqrt(np.mean(np.sum(off**2, -1)) / 2) == pytest.approx(6.0, rel=0.1)
    rng = np.random.default_rng(3)
    v = rng.normal(size=(400_000, 3))
    u = centre + radius * v / np.linalg.norm(v, axis=1, keepdims=True)
    g = np.exp(
        np.asarray(
            jax.jit(seeding.keypoint_log_density)(
                one,
                jnp.asarray(det[0], jnp.float32),
                std,
                jnp.asarray(centre, jnp.float32),
                jnp.asarray(u, jnp.float32),
            ),
            np.float64,
        )
    )
    assert 4 * np.pi * radius**2 * g.mean() == pytest.approx(1.0, abs=0.1)


def _tail_weighted(seed: int, tail: tuple[float, float], n: int = 40_000):
    """One view's wrist on its sphere: n particles of the narrow dynamics (40 mm^2 per
    axis), half replaced by keypoint draws (a 25 px detection at the prediction),
    self-normalised by `keypoint_mixture`'s log-ratio with the prior's `tail`; and n direct
    draws of that prior (narrow, or a share tail[0] of them tail[1] mm per axis; onto the
    sphere). Returns per statistic (distance from the prediction; beyond 25 mm) the weighted
    estimate, the direct one, and their difference in standard errors."""
    cam = skewed_camera()
    one = jax.tree.map(lambda a: a[0], stack([cam]))
    centre, radius = jnp.asarray([-250.0, 0.0, 1120.0]), jnp.float32(250.0)
    aim = np.array([0.4, -0.8, -0.45])
    wrist = np.asarray(centre) + 250.0 * aim / np.linalg.norm(aim)
    rng = np.random.default_rng(seed)
    onto = jax.vmap(sphere_project, in_axes=(0, None, None))
    mean = jnp.asarray(wrist, jnp.float32)
    narrow = np.sqrt(40.0)
    x = onto(mean + narrow * jnp.asarray(rng.normal(size=(n, 3)), jnp.float32), centre, radius)
    det, _ = project_points(cam, wrist[None])
    detection = jnp.asarray([det[0, 0], det[0, 1], 1.0], jnp.float32)
    tril = narrow * jnp.eye(3, dtype=jnp.float32)
    mixed, log_ratio = keypoint_mixture(
        jax.random.PRNGKey(seed),
        Proposal(keypoint_fraction=0.5),
        one,
        detection,
        jnp.float32(25.0),
        (centre, radius),
        x,
        mean[None],  # every particle's prediction alike: the mixture over them is one term
        tril,
        0.0,
        tail,
    )
    log_ratio = np.asarray(log_ratio, np.float64)
    w = np.exp(log_ratio - log_ratio.max())
    w /= w.sum()
    d = np.linalg.norm(np.asarray(mixed, np.float64) - wrist, axis=1)
    std = np.where(rng.random(n) < tail[0], tail[1], narrow)[:, None]
    y = onto(mean + jnp.asarray(std * rng.normal(size=(n, 3)), jnp.float32), centre, radius)
    dy = np.linalg.norm(np.asarray(y, np.float64) - wrist, axis=1)
    out = []
    for f, fy in ((d, dy), (d > 25.0, dy > 25.0)):
        f, fy = f.astype(np.float64), fy.astype(np.float64)
        est = np.sum(w * f)
        se = np.sqrt(np.sum(w**2 * (f - est) ** 2))
        out.append((est, fy.mean(), (est - fy.mean()) / np.hypot(se, fy.std() / np.sqrt(n))))
    return out


def test_the_one_view_tail_weighs_keypoint_draws_as_its_prior_says():
    """With one view the elbow's and wrist's prior has a tail no particle is drawn from
    (`keypoint_tail`); the keypoint draws' weights carry it. Weighted by `keypoint_mixture`,
    the mean distance from the prediction and the share beyond 25 mm agree with direct
    draws of the prior within 4 standard errors on each of seeds 0-2 (measured 2026-12-25
    over seeds 0-4: within 2.1). Without the tail in the weights the share beyond 25 mm is
    under a fifth of the prior's (measured: 0.0004 against 0.09)."""
    for seed in range(3):
        for est, want, z in _tail_weighted(seed, (0.2, 20.0)):
            assert abs(z) < 4.0, (seed, est, want)
    beyond = _tail_weighted(0, (0.2, 20.0))[1][1]  # the tail prior's share, drawn directly
    assert _tail_weighted(0, (0.0, 20.0))[1][0] < 0.2 * beyond


def _person(rng, t=5):
    return np.concatenate(
        [rng.uniform(10, 600, (t, 2, 3, 2)), rng.uniform(0.1, 1, (t, 2, 3, 1))], -1
    )


def test_csv_and_openpose_files_read_back(tmp_path):
    """A CSV with both arms and OpenPose JSON in each skeleton's order read back to the
    arrays written (the JSON's order told by --skeleton or by its keypoint count); several
    people keep the MAX_PEOPLE most confident."""
    rng = np.random.default_rng(1)
    arm = _person(rng).astype(np.float32)
    arm[2, 0, 1] = 0.0  # a miss
    write_keypoints_csv(tmp_path / "keypoints.csv", arm, "right")
    got = read_keypoints_csv(tmp_path / "keypoints.csv", "right")
    assert got.shape == (5, MAX_PEOPLE, 2, 3, 3)
    np.testing.assert_allclose(got[:, 0], arm, atol=0.006)
    assert not got[:, 1:].any()
    people = [[_person(rng, 1)[0] for _ in range(MAX_PEOPLE + 2)] for _ in range(3)]
    write_openpose_folder(tmp_path / "kp", people, "left")
    got = read_openpose_folder(tmp_path / "kp", "left")
    for t, frame in enumerate(people):
        kept = sorted(frame, key=lambda p: -p[..., 2].sum())[:MAX_PEOPLE]
        np.testing.assert_allclose(got[t], np.stack(kept), atol=1e-3)
    for name, count in (("coco", 17), ("mediapipe", 33), ("body25", 25)):
        folder = tmp_path / name
        folder.mkdir()
        flat = np.zeros((count, 3))
        for a, side in enumerate(("right", "left")):
            for k in SKELETONS[name][side]:
                flat[k] = [10 * k, 20 + a, 0.5]
        (folder / "0.json").write_text(
            json.dumps({"people": [{"pose_keypoints_2d": flat.ravel().tolist()}]})
        )
        (folder / "1.json").write_text(json.dumps({"people": []}))
        for skeleton in (name, None):
            got = read_openpose_folder(folder, "right", skeleton)
            want = [
                [10 * k, 20 + a, 0.5]
                for a, side in enumerate(("right", "left"))
                for k in SKELETONS[name][side]
            ]
            np.testing.assert_allclose(got[0, 0].reshape(6, 3), want)
            assert not got[1].any()


@pytest.mark.parametrize(
    "write,message",
    [
        (lambda d: (d / "keypoints.csv").write_text("frame,x\n0,1\n"), "lacks column"),
        (
            lambda d: (d / "keypoints").mkdir() or (d / "keypoints" / "0.json").write_text("{nope"),
            "not valid JSON",
        ),
        (
            lambda d: (
                (d / "keypoints").mkdir()
                or (d / "keypoints" / "0.json").write_text(
                    json.dumps({"people": [{"pose_keypoints_2d": [1.0] * 30}]})
                )
            ),
            "fits no known skeleton",
        ),
    ],
)
def test_bad_keypoint_files_are_one_line_errors(tmp_path, write, message):
    write(tmp_path)
    with pytest.raises(InputError, match=message):
        view_keypoints(tmp_path, "right", 1, (640, 480))


def test_keypoint_files_with_the_wrong_length_or_far_outside_are_refused(tmp_path):
    arm = _person(np.random.default_rng(2), 4).astype(np.float32)
    write_keypoints_csv(tmp_path / "keypoints.csv", arm, "right")
    with pytest.raises(InputError, match="4 frames of keypoints but the video has 5"):
        view_keypoints(tmp_path, "right", 5, (640, 480))
    arm[1, 0, 2, 0] = 2000.0
    write_keypoints_csv(tmp_path / "keypoints.csv", arm, "right")
    with pytest.raises(InputError, match="frame 1: a keypoint lies outside"):
        view_keypoints(tmp_path, "right", 4, (640, 480))


def test_the_command_line_refuses_a_broken_keypoint_file_and_can_ignore_it(tmp_path):
    """`hjm synth --keypoints csv` writes keypoints the sequence then has; a broken file makes
    `hjm track` exit 2 with one line and write nothing, unless `--no-keypoints`."""
    seq = tmp_path / "seq"
    run = lambda *a: subprocess.run(
        [sys.executable, "-m", "hjm_jax.app.cli", *a], capture_output=True, text=True
    )  # noqa: E731
    made = run("synth", "gesture", "--frames", "6", "--keypoints", "csv", "--out", str(seq))
    assert made.returncode == 0, made.stderr
    loaded = hjm.load_sequence(seq)
    assert loaded.has_keypoints and loaded.keypoints[0].shape == (6, MAX_PEOPLE, 2, 3, 3)
    lines = (seq / "keypoints.csv").read_text().splitlines()
    (seq / "keypoints.csv").write_text("\n".join(lines[:-1]) + "\n")
    out = tmp_path / "t.csv"
    bad = run("track", str(seq), "--out", str(out))
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "keypoints.csv" in bad.stderr
    assert not out.exists()
    ok = run("track", str(seq), "--dry-run", "--no-keypoints")
    assert ok.returncode == 0, ok.stderr


def test_the_simulated_detector_errs_as_detectors_do():
    """Over 6 seeds of a 600-frame swing (forearms ~70 px long): the subject's own
    detections' median error 0.08-0.25 forearm lengths and mean 0.12-0.35 (swaps included;
    measured 0.17 and 0.25 there, 0.16 and 0.25 on the realistic scenes' 34 px forearms:
    5-6 and 8 px); swaps, runs of misses and a second person all occur; confidence falls with
    the error (rank correlation below -0.2)."""
    from scipy.stats import spearmanr

    cam = camera_from_dict(
        {
            "width": 640,
            "height": 480,
            "K": [[1000.0, 0, 320], [0, 1000, 240], [0, 0, 1]],
            "dist": [0.0] * 5,
            "R": [[1.0, 0, 0], [0, 0, -1], [0, 1, 0]],
            "t": [0.0, 1300.0, 3500.0],
        }
    )
    truth = swing_motion(600, fps=60.0)
    body = complete_body(
        {"right_shoulder": truth[:, 0], "right_elbow": truth[:, 1], "right_wrist": truth[:, 2]}
    )
    arms = np.stack(
        [
            np.stack([body[f"{a}_{j}"] for j in ("shoulder", "elbow", "wrist")], 1)
            for a in ("right", "left")
        ],
        1,
    )
    uv, _ = project_points(cam, arms)
    medians, means, swaps, seconds, rho = [], [], 0, 0, []
    for seed in range(6):
        people, subject = detector.simulate(uv, cam.size, np.random.default_rng(seed))
        own = np.stack([p[s][0] for p, s in zip(people, subject, strict=True)])
        ok = own[..., 2] > 0
        err = np.linalg.norm(own[..., :2] - uv[:, 0], axis=-1)
        swapped = err[ok].max() > 40.0
        swaps += swapped
        seconds += any(len(p) > 1 for p in people)
        medians.append(np.median(err[ok]))
        means.append(err[ok].mean())
        rho.append(spearmanr(err[ok], own[..., 2][ok]).statistic)
        assert (~ok).any(axis=0).all()  # every joint missed somewhere
    fore = np.linalg.norm(uv[:, 0, 2] - uv[:, 0, 1], axis=-1).mean()
    assert 0.08 <= np.median(medians) / fore <= 0.25 and 0.12 <= np.median(means) / fore <= 0.35
    assert swaps >= 3 and seconds >= 3 and np.median(rho) < -0.2


@pytest.fixture(scope="module")
def detected():
    """A 48-frame rendered swing, its other arm, and keypoints of both arms from the
    truth with 2 px noise."""
    frames, cam, truth = rendered_sequence(48, seed=2)
    body = complete_body(
        {"right_shoulder": truth[:, 0], "right_elbow": truth[:, 1], "right_wrist": truth[:, 2]}
    )
    other = np.stack([body[f"left_{j}"] for j in ("shoulder", "elbow", "wrist")], 1)
    rng = np.random.default_rng(0)
    uv, _ = project_points(cam, truth)
    ouv, _ = project_points(cam, other)
    uv = uv + rng.normal(0, 2.0, uv.shape)
    ouv = ouv + rng.normal(0, 2.0, ouv.shape)
    return frames, cam, truth, uv, ouv


def _with(frames, cam, truth, kp):
    return dataclasses.replace(
        hjm.Sequence.from_arrays(frames, cam, truth[0], truth), keypoints=[kp]
    )


def _keypoints(uv, ouv):
    kp = np.zeros((len(uv), MAX_PEOPLE, 2, 3, 3), np.float32)
    kp[:, 0, 0, :, :2], kp[:, 0, 0, :, 2] = uv, 0.9
    kp[:, 0, 1, :, :2], kp[:, 0, 1, :, 2] = ouv, 0.9
    return kp


def _image_error(track, cam, truth, frames):
    a, _ = project_points(cam, track.joints[frames])
    b, _ = project_points(cam, truth[frames])
    return np.linalg.norm(a - b, axis=-1)[:, 1:].mean()


# Elbow and wrist mean image error (px) over frames 12-47, measured over tracker seeds 0-5
# (2026-12-17): clean keypoints 1.74-1.93, swapped 1.75-2.37, a second person 1.74-1.93
# (keypoints alone), missed with the images 0.80-1.22 (keypoints alone: 18-26, the dynamics
# coasting); detections 15 px to the side 14.8-15.0. The bound: 2.5 times the worst, rounded.
SCENARIO_BOUND = 6.0


def keypoints_alone() -> hjm.Settings:
    """The image terms off: the keypoints, the flexion prior and the dynamics."""
    s = hjm.Settings()
    terms = tuple(
        t if t.kind == "density" or t.region == "flexion" else t._replace(weight=0.0)
        for t in s.likelihood.terms
    )
    return s.replace(terms=terms, drift=0.0, template_drift=0.0)


@pytest.mark.parametrize("scenario", ["swapped", "second person", "missed"])
def test_swaps_misses_and_a_second_person_do_not_pull_the_track(detected, scenario):
    """Frames 12-36 of the keypoints altered: the arm labels swapped, or a second person
    40 px to the side listed first (both tracked from the keypoints alone, the images off);
    or this arm missed (with the images, which bridge it). Over tracker seeds 0-2 the elbow
    and wrist stay within SCENARIO_BOUND px of the truth (mean over frames 12-47). The same
    tracker from the keypoints alone, fed this arm's detections 15 px to the side, ends
    farther than that: it follows its keypoints, so the bound can fail."""
    frames, cam, truth, uv, ouv = detected
    kp = _keypoints(uv, ouv)
    run = slice(12, 37)
    settings = keypoints_alone()
    if scenario == "swapped":
        kp[run, 0, [0, 1]] = kp[run, 0, [1, 0]]
        # The term's own robustness, as measured: the run is not untangled first.
        settings = settings.replace(
            likelihood=settings.likelihood._replace(keypoint_untangle_time=False)
        )
    elif scenario == "missed":
        kp[run, 0, 0, :, 2] = 0.0
        settings = hjm.Settings()
    else:
        kp[run, 1] = kp[run, 0]
        kp[run, 1, :, :, 0] += 40.0
        kp[run, [0, 1]] = kp[run, [1, 0]]
    seq = _with(frames, cam, truth, kp)
    later = np.arange(12, 48)
    # The forward pass, as the bound was measured (the backward pass is tested apart).
    run = dict(particles=100, settings=settings, smooth=False)
    errors = [
        _image_error(hjm.track(seq, seed=seed, **run), cam, truth, later) for seed in range(3)
    ]
    assert max(errors) < SCENARIO_BOUND, (scenario, errors)
    shifted = _keypoints(uv + [15.0, 0.0], ouv)
    misled = hjm.track(
        _with(frames, cam, truth, shifted), particles=100, settings=keypoints_alone(), smooth=False
    )
    assert _image_error(misled, cam, truth, later) > SCENARIO_BOUND


def test_a_swap_run_is_untangled_before_tracking(detected):
    """Frames 12-36 with the arm labels swapped: `untangled_in_time` gives back the
    detections as they were (`--dry-run` says how many frames it puts right), and `track`
    at the defaults runs on them (the same joints, bit
    for bit, as tracking the untangled sequence with the untangling off)."""
    frames, cam, truth, uv, ouv = detected
    clean = _keypoints(uv, ouv)
    kp = clean.copy()
    kp[12:37, 0, [0, 1]] = kp[12:37, 0, [1, 0]]
    seq = _with(frames, cam, truth, kp)
    untangled = seq.untangled_in_time()
    np.testing.assert_array_equal(untangled.keypoints[0], clean)
    assert "arms' labels swapped in 25 frames" in describe(seq, resolve())
    assert "swapped in" not in describe(untangled, resolve())
    off = hjm.Settings().replace(
        likelihood=hjm.Settings().likelihood._replace(keypoint_untangle_time=False)
    )
    run = dict(particles=50, smooth=False)
    np.testing.assert_array_equal(
        hjm.track(seq, **run).joints, hjm.track(untangled, settings=off, **run).joints
    )


def test_the_naive_filter_and_batches_use_keypoints_too(detected):
    """The naive filter's whole-arm likelihood folds the keypoint terms as the factors do:
    from the keypoints alone (N = 12 per joint, root fixed) it follows detections moved
    15 px to the side (image error over 8 px; measured 23-50 over seeds 0-2, its 144
    whole-arm particles following them loosely) where the images alone stay near the truth
    (under 4 px; measured 0.7-0.8). `track_batch` of a sequence with keypoints
    and one without gives each the track it gets alone."""
    frames, cam, truth, uv, ouv = detected
    shifted = _with(frames, cam, truth, _keypoints(uv + [15.0, 0.0], ouv))
    later = np.arange(12, 48)
    naive = dict(particles=12, method="naive", root="fixed")
    moved = hjm.track(shifted, settings=keypoints_alone(), **naive)
    assert _image_error(moved, cam, truth, later) > 8.0
    plain = hjm.track(shifted.without_keypoints(), **naive)
    assert _image_error(plain, cam, truth, later) < 4.0
    clean = _with(frames, cam, truth, _keypoints(uv, ouv))
    both = hjm.track_batch([clean, clean.without_keypoints()], particles=30)
    alone = [hjm.track(s, particles=30) for s in (clean, clean.without_keypoints())]
    for b, a in zip(both, alone, strict=True):
        np.testing.assert_array_equal(b.joints, a.joints)


def test_a_sequence_with_keypoints_is_smoothed_by_default(detected):
    """At the defaults a sequence with keypoints gets the backward pass: its track is
    `smooth=True`'s bit for bit, with the smoothed effective sample size beside it; with
    `smooth=False` the forward pass's, which differs (N = 30, as the batch test above)."""
    frames, cam, truth, uv, ouv = detected
    seq = _with(frames, cam, truth, _keypoints(uv, ouv))
    default = hjm.track(seq, particles=30)
    asked = hjm.track(seq, particles=30, smooth=True)
    forward = hjm.track(seq, particles=30, smooth=False)
    np.testing.assert_array_equal(default.joints, asked.joints)
    assert "smoothed_ess" in default.info and "smoothed_ess" not in forward.info
    assert np.abs(default.joints - forward.joints).max() > 0.1


def test_the_step_variance_with_keypoints_in_several_views_is_their_own(detected):
    """Where keypoints are scored in several views the dynamics' step is
    `keypoint_step_variance`; with one view, or without keypoints, `step_variance`: each
    track is unchanged by the other field (bit for bit) and changed by its own (N = 30, as
    above; two views: the one camera twice)."""
    frames, cam, truth, uv, ouv = detected
    kp = _keypoints(uv, ouv)
    one = _with(frames, cam, truth, kp)
    two = dataclasses.replace(
        hjm.Sequence.from_arrays([frames, frames], [cam, cam], truth[0], truth),
        keypoints=[kp, kp],
    )
    d = hjm.Settings().dynamics

    def joints(s, **dynamics):
        settings = hjm.Settings().replace(dynamics=d._replace(**dynamics))
        return hjm.track(s, particles=30, settings=settings, smooth=False).joints

    for s, own, other in [
        (two, "keypoint_step_variance", "step_variance"),
        (one, "step_variance", "keypoint_step_variance"),
        (two.without_keypoints(), "step_variance", "keypoint_step_variance"),
    ]:
        base = joints(s)
        np.testing.assert_array_equal(joints(s, **{other: (5.0, 5.0, 5.0)}), base)
        assert np.abs(joints(s, **{own: (5.0, 5.0, 5.0)}) - base).max() > 0.1, own


def test_a_first_track_with_keypoints_lowers_each_program_once(detected):
    """As without keypoints (test_tracking): the chunk program compiled ahead takes the
    chunk's keypoints as the track passes them, and the backward pass's programs compiled
    during the forward pass are the ones it runs (N = 23: programs no other test
    compiles)."""
    frames, cam, truth, uv, ouv = detected
    seq = _with(frames, cam, truth, _keypoints(uv, ouv))
    with program_events() as events:
        hjm.track(seq, particles=23)
    assert events["lower"]["jit(start)"] == 1, events
    assert events["lower"]["jit(run_chunk)"] == 1, events
    # The backward pass (on by default with keypoints) compiled beside the forward pass,
    # once: its own calls find both programs compiled.
    for name in ("jit(last_frame)", "jit(backward_chunk)"):
        assert events["lower"][name] == 1 and events["compile"][name] == 1, events


def test_tracking_works_with_jax_64_bit_mode_on(tmp_path):
    """A user (or a library: aniposelib 0.8 does) may turn on JAX's 64-bit mode for the
    whole process: the filter still runs (its factors' branches agree in float32) and
    tracks a short sequence as well as without it (the wrist's mean 3D error within 5 mm
    of the 32-bit run's; measured 24.8 and 24.3 mm)."""
    script = """
import sys, jax
sys.path.insert(0, "tests")
if sys.argv[1] == "64":
    jax.config.update("jax_enable_x64", True)
import numpy as np, hjm_jax as hjm
from helpers import rendered_sequence
frames, cam, truth = rendered_sequence(12, seed=4)
track = hjm.track(hjm.Sequence.from_arrays(frames, cam, truth[0], truth), particles=40)
print(hjm.evaluate(track, truth)["right_wrist"]["mean_3d"])
"""
    errors = []
    for bits in ("32", "64"):
        run = subprocess.run([sys.executable, "-c", script, bits], capture_output=True, text=True)
        assert run.returncode == 0, run.stderr[-2000:]
        errors.append(float(run.stdout.split()[-1]))
    assert abs(errors[0] - errors[1]) < 5.0, errors


def test_init_from_keypoints_triangulates_frame_0_and_measures_the_bones(tmp_path):
    """`hjm init --from-keypoints` on two views of simulated keypoints (reach, seeds 0-2):
    every joint of frame 0 within 60 mm of the truth and the pose's bones, the medians over
    the sequence's triangulated keypoints, within 50 mm of their lengths (measured: joints
    9-31 mm, bones 4-33 mm off; bounds about 1.5 times, rounded); it refuses to replace
    init.json without --force."""
    from hjm_jax.app.cli import main

    for seed in range(3):
        seq = tmp_path / f"s{seed}"
        assert (
            main(
                [
                    "synth",
                    "reach",
                    "--views",
                    "2",
                    "--frames",
                    "40",
                    "--seed",
                    str(seed),
                    "--keypoints",
                    "csv",
                    "--out",
                    str(seq),
                ]
            )
            == 0
        )
        given = json.loads((seq / "init.json").read_text())  # the arm, and the torso's points
        truth = {n: given[n] for n in joint_names("right")}
        assert main(["init", str(seq), "--from-keypoints"]) == 2  # init.json exists
        assert main(["init", str(seq), "--from-keypoints", "--force"]) == 0
        got = json.loads((seq / "init.json").read_text())
        pose = np.array([got[k] for k in truth])
        true = np.array([truth[k] for k in truth])
        assert np.all(np.linalg.norm(pose - true, axis=1) < 60.0), seed
        bones = np.linalg.norm(np.diff(pose, axis=0), axis=1)
        assert np.all(np.abs(bones - np.linalg.norm(np.diff(true, axis=0), axis=1)) < 50.0)


def test_init_from_keypoints_of_both_arms(tmp_path):
    """`hjm init --from-keypoints --arm both` on two views of simulated keypoints of both
    arms: each arm solved on its own (the right arm's joints exactly those of `--arm
    right`), six joints within 110 mm of the truth and bones within 95 mm, in at least 3 of
    seeds 0-3 (measured on seeds 10-15: 5 of 6 solved, joints 18-75 mm, bones 2-62 mm off;
    the sixth refused in one line, a wrist seen in one view whose ray misses its sphere)."""
    from hjm_jax.app.cli import main

    good = 0
    for seed in range(4):
        seq = tmp_path / f"s{seed}"
        argv = ["--views", "2", "--frames", "40", "--seed", str(seed), "--keypoints", "csv"]
        assert main(["synth", "reach", *argv, "--arm", "both", "--out", str(seq)]) == 0
        given = json.loads((seq / "init.json").read_text())  # the arms, the neck and pelvis
        truth = {n: given[n] for n in joint_names("both")}
        if main(["init", str(seq), "--from-keypoints", "--arm", "both", "--force"]) != 0:
            continue
        got = json.loads((seq / "init.json").read_text())
        assert list(got) == list(truth)
        right = tmp_path / f"right{seed}.json"
        assert main(["init", str(seq), "--from-keypoints", "--out", str(right)]) == 0
        assert json.loads(right.read_text()) == {k: got[k] for k in list(got)[:3]}
        pose = np.array([got[k] for k in truth]).reshape(2, 3, 3)
        true = np.array([truth[k] for k in truth]).reshape(2, 3, 3)
        bones = np.linalg.norm(np.diff(pose, axis=1), axis=-1)
        true_bones = np.linalg.norm(np.diff(true, axis=1), axis=-1)
        near = np.all(np.linalg.norm(pose - true, axis=-1) < 110.0)
        good += bool(near and np.all(np.abs(bones - true_bones) < 95.0))
    assert good >= 3, good


def ring_cameras(n: int):
    """`n` cameras on a ring 4 m about the origin at shoulder height, looking at the body,
    with skew and distortion, 640 x 480."""
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n + 0.3
        eye = np.array([4000 * np.cos(a), 4000 * np.sin(a), 1400.0])
        R = look_at(eye, np.array([0.0, 0.0, 1200.0]))
        K = [[700.0 + 10 * i, 0.5, 320], [0, 705, 240], [0, 0, 1]]
        d = {"width": 640, "height": 480, "K": K, "dist": [0.05, -0.02, 0.001, 0.0, 0.0]}
        cams.append(camera_from_dict({**d, "R": R.tolist(), "t": (-R @ eye).tolist()}))
    return cams


def _untangle_reference(cams, det, std, lk):
    """`untangle_swaps`'s choice by brute force in float64: every minority of views
    relabelled, each arm's joint triangulated by `geometry.triangulate` (DLT refined on the
    pixel error), the robust misfit of every detection plus each swapped view's prior.
    Returns (the chosen views' mask, the margin in nats to the next choice)."""
    from hjm_jax.data.geometry import reproject, triangulate

    num_views = len(cams)
    totals = {}
    for choice in itertools.product((0, 1), repeat=num_views):
        if 2 * sum(choice) >= num_views:
            continue
        total = sum(choice) * np.log((1 - lk.keypoint_swap) / lk.keypoint_swap)
        for arm in (0, 1):
            for j in range(3):
                slots = [c ^ arm for c in choice]
                seen = [v for v in range(num_views) if det[v, slots[v], j, 2] > 0]
                if len(seen) < 2:
                    continue
                x = triangulate([cams[v] for v in seen], [det[v, slots[v], j, :2] for v in seen])
                for v in seen:
                    d2 = np.sum((reproject(cams[v], x) - det[v, slots[v], j, :2]) ** 2)
                    fit = np.exp(-0.5 * d2 / std[v, j] ** 2) + lk.keypoint_outlier
                    total += det[v, slots[v], j, 2] * (np.log1p(lk.keypoint_outlier) - np.log(fit))
        totals[choice] = total
    ranked = sorted(totals, key=totals.get)
    return np.array(ranked[0], bool), totals[ranked[1]] - totals[ranked[0]]


def test_swaps_untangled_across_views_match_a_brute_force_reference():
    """`untangle_swaps` on 3 and 4 views of both arms (detections 3 px off, a tenth missed,
    a random minority of views swapped, now and then a gross outlier), 40 cases each: its
    choice is the float64 brute-force reference's wherever that one's margin exceeds 1 nat,
    in at least 60 such cases (measured: all 72 of them), and the true swaps are found in at
    least 70 of 80 (measured: 76; the rest hidden by misses and outliers). With one and two
    views the detections come back as given."""
    from hjm_jax.arm.regions import Geometry
    from hjm_jax.arm.terms import keypoint_std_px, untangle_swaps

    lk = hjm.Settings().likelihood
    rng = np.random.default_rng(7)
    untangle = jax.jit(untangle_swaps, static_argnums=0)
    agree = decisive = found = 0
    for views in (3, 4):
        cams = ring_cameras(views)
        stacked = stack(cams)
        for _ in range(40):
            right = np.array([[-180.0, 0, 1400], [-200, 30, 1110], [-150, -150, 900]])
            right = right + rng.normal(0, 80, (3, 3))
            left = right * [-1, 1, 1] + rng.normal(0, 80, (3, 3))
            det = np.zeros((views, 2, 3, 3))
            for v, cam in enumerate(cams):
                for arm, pose in enumerate((right, left)):
                    uv, _ = project_points(cam, pose)
                    det[v, arm, :, :2] = uv + rng.normal(0, 3.0, (3, 2))
                    det[v, arm, :, 2] = rng.uniform(0.5, 1.0, 3)
            det[..., 2] *= rng.uniform(size=det.shape[:-1]) > 0.1
            outlier = rng.uniform(size=det.shape[:-1]) < 0.02
            det[..., :2] += outlier[..., None] * rng.normal(0, 80, det.shape[:-1] + (2,))
            swapped = np.zeros(views, bool)
            if rng.uniform() < 0.7:
                swapped[rng.integers(views)] = True
            det[swapped] = det[swapped][:, ::-1]
            depths = np.stack([(c.R @ right.T + c.t[:, None])[2] for c in cams])
            geometry = Geometry(jnp.zeros((views, 2)), jnp.asarray(depths, jnp.float32))
            std = np.stack(
                [np.asarray(keypoint_std_px(lk, stacked, geometry, j)) for j in range(3)], 1
            )
            got = np.asarray(untangle(lk, stacked, geometry, jnp.asarray(det, jnp.float32)))
            chose = ~np.all(np.isclose(got, det, atol=1e-3), axis=(1, 2, 3))
            want, margin = _untangle_reference(cams, det, std, lk)
            if margin > 1.0:
                decisive += 1
                agree += np.array_equal(chose, want)
            found += np.array_equal(chose, swapped)
    assert agree == decisive and decisive >= 60, (agree, decisive)
    assert found >= 70, found
    for views in (1, 2):
        cams = stack(ring_cameras(views))
        det = jnp.asarray(rng.uniform(1, 400, (views, 2, 3, 3)), jnp.float32)
        geometry = Geometry(jnp.zeros((views, 2)), jnp.full((views, 3), 4000.0))
        np.testing.assert_array_equal(untangle_swaps(lk, cams, geometry, det), det)
