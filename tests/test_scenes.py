"""Scenes: renderer geometry, motion files, built-in motions, synth determinism, the demo."""

import json

import cv2
import numpy as np
import pytest
from helpers import random_camera

from hjm_jax.app.cli import main
from hjm_jax.data.calibration import project_points
from hjm_jax.data.sequence import load_sequence
from hjm_jax.joints import joint_names
from hjm_jax.scenes import motions
from hjm_jax.scenes.render import ViewRenderer


def _cv2_with_skew(cam, pts):
    """Independent projection: cv2.projectPoints without skew, then u += skew * y_d."""
    rvec, _ = cv2.Rodrigues(np.asarray(cam.R))
    K = np.asarray(cam.K, float).copy()
    skew, K[0, 1] = K[0, 1], 0.0
    px, _ = cv2.projectPoints(
        np.asarray(pts, float), rvec, np.asarray(cam.t), K, np.asarray(cam.dist)
    )
    px = px.reshape(-1, 2)
    yd = (px[:, 1] - K[1, 2]) / K[1, 1]
    return px + np.stack([skew * yd, 0 * yd], -1)


@pytest.mark.parametrize("seed", range(3))
def test_rendered_joint_lands_on_the_projected_pixel(seed):
    rng = np.random.default_rng(seed)
    cam = random_camera(rng, skew=rng.uniform(-4, 4))
    view = ViewRenderer(cam, np.zeros((480, 640, 3), np.uint8))
    checked = 0
    for _ in range(4):
        point = rng.normal([0, 0, 1300], [250, 150, 200])
        want = _cv2_with_skew(cam, point[None])[0]
        if not (40 < want[0] < 600 and 40 < want[1] < 440):
            continue  # too near the border for a whole ball
        checked += 1
        canvas = np.zeros_like(view.background)
        (c,), (z,) = view.ideal(point[None])
        r = 15.0 * view.f / z  # a 15 mm ball at the joint
        view._capsule(canvas, c, c, r, r, np.full(3, 255.0), np.full(3, 255.0), 1.0, 0.0)
        img = view.finish(canvas, rng, 0.0).astype(float)[..., 0]
        ys, xs = np.nonzero(img > 0)
        wts = img[ys, xs]
        got = np.array([np.sum(xs * wts), np.sum(ys * wts)]) / wts.sum()
        # A ball's image under distortion is not exactly centred on its centre's projection;
        # for a ball a few pixels wide the offset is well under half a pixel.
        np.testing.assert_allclose(got, want, atol=0.5)
    assert checked >= 3, checked  # measured: all 4 points inside for seeds 0-2


def test_motion_file_round_trip(tmp_path):
    m = motions.built_in("wave", 30, 60, seed=2)
    motions.write_motion(tmp_path / "m.csv", m)
    back = motions.read_motion(tmp_path / "m.csv")
    assert set(back) == set(m)
    for k in m:
        np.testing.assert_allclose(back[k], m[k], atol=1e-4)
    # The arm alone is a valid motion too; body points are then placed by the renderer.
    header = (tmp_path / "m.csv").read_text().splitlines()[0].split(",")
    assert header[:4] == ["frame", "right_shoulder_x", "right_shoulder_y", "right_shoulder_z"]


@pytest.mark.parametrize("name", sorted(motions.BUILT_IN))
def test_built_in_motions_are_human(name):
    for seed in range(3):
        m = motions.built_in(name, 240, 60, seed=seed)
        s, e, w = m["right_shoulder"], m["right_elbow"], m["right_wrist"]
        for a, b in ((s, e), (e, w)):
            bone = np.linalg.norm(b - a, axis=-1)
            np.testing.assert_allclose(bone, bone[0], rtol=1e-6)
        u, f = e - s, w - e
        cos = np.sum(u * f, -1) / np.linalg.norm(u, axis=-1) / np.linalg.norm(f, axis=-1)
        flexion = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        # within the human range, and the elbow does bend (measured ranges 28-127 degrees)
        assert flexion.max() <= 150.0 + 1e-6 and flexion.max() - flexion.min() > 25.0
        speed = np.linalg.norm(np.diff(w, axis=0), axis=-1) * 60 / 1000  # m/s
        # A jab's fist peaks at 8-10 m/s in captured boxing; everything else stays below 3.6.
        assert speed.max() < (9.5 if name == "jab" else 3.6), speed.max()
        if name in ("walk", "approach"):
            assert np.linalg.norm(s[-1] - s[0]) > 1000.0
        if name == "approach":  # towards the camera (it looks along +y)
            assert s[-1, 1] - s[0, 1] < -1000.0
    fast = max(
        np.linalg.norm(
            np.diff(motions.built_in("throw", 240, 60, s)["right_wrist"], axis=0), axis=-1
        ).max()
        for s in range(3)
    )
    assert fast * 60 / 1000 > 2.0  # throws reach fast wrist speeds
    # Jabs move the wrist 100-150 mm between frames at 60 Hz at their fastest (measured
    # 127-133 mm over seeds 0-3), as captured boxing does.
    jabs = [
        np.linalg.norm(np.diff(motions.built_in("jab", 240, 60, s)["right_wrist"], axis=0), axis=-1)
        for s in range(3)
    ]
    assert all(100.0 < j.max() < 150.0 for j in jabs)


def test_synth_deterministic_and_complete(tmp_path, capsys):
    argv = ["synth", "gesture", "--frames", "12", "--seed", "5"]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0
    assert main([*argv, "--out", str(tmp_path / "b")]) == 0
    a, b = load_sequence(tmp_path / "a"), load_sequence(tmp_path / "b")
    assert a.num_frames == 12 and a.truth.shape == (12, 3, 3)
    for fa, fb in zip(a.iter_frames(), b.iter_frames(), strict=True):
        np.testing.assert_array_equal(fa, fb)
    assert (tmp_path / "a" / "camera.json").read_text() == (
        tmp_path / "b" / "camera.json"
    ).read_text()
    assert (tmp_path / "a" / "truth.csv").read_bytes() == (
        tmp_path / "b" / "truth.csv"
    ).read_bytes()
    # Views around the subject; rerunning replaces the earlier sequence.
    assert (
        main(["synth", "box", "--frames", "8", "--views", "3", "--out", str(tmp_path / "a")]) == 0
    )
    seq = load_sequence(tmp_path / "a")
    assert seq.num_views == 3 and not (tmp_path / "a" / "video.mp4").exists()
    cams = [json.loads((tmp_path / "a" / f"cam{i}" / "camera.json").read_text()) for i in range(3)]
    assert len({round(c["R"][2][0], 3) for c in cams}) == 3  # three different viewing directions
    assert main(["synth", "--list"]) == 0
    assert "walk" in capsys.readouterr().out


def test_synth_both_arms_from_a_motion_file(tmp_path, capsys):
    """`--arm both`: the motion file's two arms are the truth's six joints and init.json's;
    a motion file lacking the left arm is refused; the one-arm synth of the same file
    renders the same frames (the arm given is the same body) with the right arm's truth."""
    m = motions.built_in("wave", 6, 60, seed=1)
    m["left_elbow"] = m["left_shoulder"] + np.array([30.0, -40.0, -280.0])
    m["left_wrist"] = (
        m["left_elbow"] + np.array([20.0, -200.0, -120.0]) * np.linspace(0.5, 1.0, 6)[:, None]
    )
    motions.write_motion(tmp_path / "m.csv", m)
    out = tmp_path / "both"
    assert main(["synth", str(tmp_path / "m.csv"), "--arm", "both", "--out", str(out)]) == 0
    seq = load_sequence(out, arm="both")
    want = np.stack([m[n] for n in joint_names("both")], 1)
    np.testing.assert_allclose(seq.truth, want, atol=1e-3)  # 4 decimals, then 3
    np.testing.assert_allclose(seq.init, want[0], atol=1e-3)
    right = tmp_path / "right"
    assert main(["synth", str(tmp_path / "m.csv"), "--out", str(right)]) == 0
    one = load_sequence(right)
    np.testing.assert_allclose(one.truth, want[:, :3], atol=1e-3)
    for fa, fb in zip(seq.iter_frames(), one.iter_frames(), strict=True):
        np.testing.assert_array_equal(fa, fb)
    del m["left_wrist"]
    motions.write_motion(tmp_path / "m.csv", m)
    capsys.readouterr()
    assert main(["synth", str(tmp_path / "m.csv"), "--arm", "both", "--out", str(out)]) == 2
    assert "lacks 'left_wrist_x'" in capsys.readouterr().err


def test_synth_bad_input(tmp_path, capsys):
    assert main(["synth", "moonwalk", "--out", str(tmp_path / "x")]) == 2
    assert "moonwalk" in capsys.readouterr().err
    assert (
        main(
            [
                "synth",
                "wave",
                "--out",
                str(tmp_path / "x"),
                "--background",
                str(tmp_path / "no.png"),
            ]
        )
        == 2
    )
    assert "--background" in capsys.readouterr().err
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "keep.txt").write_text("mine")
    assert main(["synth", "wave", "--out", str(tmp_path / "notes")]) == 2
    assert (tmp_path / "notes" / "keep.txt").read_text() == "mine"
    assert not (tmp_path / "x").exists()


def test_synth_with_a_photo_background(tmp_path):
    photo = np.random.default_rng(0).integers(0, 256, (300, 400, 3), np.uint8)
    cv2.imwrite(str(tmp_path / "bg.png"), photo)
    assert (
        main(
            [
                "synth",
                "reach",
                "--frames",
                "5",
                "--out",
                str(tmp_path / "s"),
                "--background",
                str(tmp_path / "bg.png"),
            ]
        )
        == 0
    )
    assert load_sequence(tmp_path / "s").num_frames == 5


def test_demo_end_to_end(tmp_path):
    from hjm_jax.app import demo

    out = tmp_path / "demo"
    lines = []
    summary = demo.run(out, frames=60, log=lines.append)
    for name in demo.OUTPUTS:
        assert (out / name).exists(), name
    assert load_sequence(out / "sequence").num_frames == 60
    ev, still = summary["evaluation"], summary["do_nothing"]
    assert ev["right_wrist"]["mean_3d"] < still["right_wrist"]["mean_3d"]
    assert "seed Table 1" in lines[0]
    # A second run replaces its own files and keeps anything else.
    (out / "mine.txt").write_text("keep")
    demo.run(out, frames=60, log=lines.append)
    assert (out / "mine.txt").read_text() == "keep"


def test_realistic_synth_renders_a_small_subject_over_a_photograph(tmp_path, capsys):
    """--realistic: cameras 3-5 m away with an ordinary lens, so the upper arm is 40-90 px
    long at 640x480 (computed from the written camera and truth, not from the renderer), a
    built-in photograph behind; photo:NAME picks one; bad values fail with one line."""
    out = tmp_path / "r"
    assert main(["synth", "gesture", "--realistic", "--frames", "4", "--out", str(out)]) == 0
    seq = load_sequence(out)
    cam = seq.cameras[0]
    uv, _ = project_points(cam, seq.truth[0])
    upper = np.linalg.norm(uv[1] - uv[0])
    assert 35.0 <= upper <= 95.0
    eye = -np.asarray(cam.R).T @ np.asarray(cam.t)
    assert 2800.0 <= np.linalg.norm(seq.truth[0, 0] - eye) <= 5600.0
    assert 600.0 <= cam.K[0][0] <= 900.0
    frames = np.stack(list(seq.views[0].iter_frames()))
    # A photograph, not the procedural background: compare with the same seed rendered over
    # procedural clutter at the same distance.
    other = tmp_path / "p"
    argv = ["synth", "gesture", "--distance", "3000:5000", "--clothing", "plain"]
    assert main([*argv, "--frames", "4", "--out", str(other)]) == 0
    assert not np.array_equal(frames, np.stack(list(load_sequence(other).views[0].iter_frames())))
    named = tmp_path / "n"
    photo = ["--background", "photo:cat"]
    assert main(["synth", "reach", "--frames", "3", *photo, "--out", str(named)]) == 0
    capsys.readouterr()
    for bad, says in [
        (["--background", "photo:nope"], "no built-in photo 'nope'"),
        (["--distance", "100"], "--distance"),
        (["--distance", "4000:3000"], "--distance"),
        (["--occluders", "-1"], "--occluders"),
    ]:
        assert main(["synth", "reach", "--frames", "3", *bad, "--out", str(tmp_path / "x")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and says in err[0]
        assert not (tmp_path / "x").exists()
