"""`hjm init`: init.json from clicked pixels, against the rendered truth it was clicked from."""

import json

import numpy as np
import pytest

from hjm_jax.app.cli import main
from hjm_jax.data.calibration import project_points
from hjm_jax.data.files import load_init
from hjm_jax.data.geometry import centre, normalised, ray_sphere
from hjm_jax.joints import joint_names
from hjm_jax.scenes.motions import built_in
from hjm_jax.scenes.synth import place_cameras

NAMES = joint_names("right")


@pytest.fixture(scope="module")
def rig():
    """Three cameras (skew and distortion on, 3.5-4.5 m away) and a pose at frame 0."""
    points = built_in("throw", 60, 60.0, 3)
    pose = np.stack([points[n][0] for n in NAMES])
    cams = place_cameras(
        np.concatenate(list(points.values())), 3, np.random.default_rng(5), (3500.0, 4500.0)
    )
    return cams, pose


def _folder(root, cams):
    root.mkdir(parents=True, exist_ok=True)
    dirs = [root] if len(cams) == 1 else [root / f"cam{i}" for i in range(len(cams))]
    for d, c in zip(dirs, cams, strict=True):
        d.mkdir(exist_ok=True)
        (d / "camera.json").write_text(json.dumps(c.to_dict()))
    return root


def _clicks(path, cams, pose, noise=0.0, rng=None, names=NAMES):
    data = {}
    for i, c in enumerate(cams):
        uv, _ = project_points(c, pose)
        if noise:
            uv = uv + rng.normal(0.0, noise, uv.shape)
        data[f"cam{i}"] = {n: uv[j].tolist() for j, n in enumerate(names)}
    path.write_text(json.dumps(data))
    return path


def test_normalised_inverts_the_projection(rig):
    cams, pose = rig
    for c in cams:
        assert abs(c.K[0, 1]) > 0 and np.abs(c.dist).max() > 0  # skew and distortion on
        uv, _ = project_points(c, pose)
        x_cam = pose @ c.R.T + c.t
        np.testing.assert_allclose(normalised(c, uv), x_cam[:, :2] / x_cam[:, 2:], atol=1e-9)


def test_three_views_triangulate_the_truth(tmp_path, rig, capsys):
    cams, pose = rig
    seq = _folder(tmp_path / "seq", cams)
    clicks = _clicks(tmp_path / "clicks.json", cams, pose)
    assert main(["init", str(seq), "--pixels", str(clicks)]) == 0
    np.testing.assert_allclose(load_init(seq / "init.json"), pose, atol=2e-3)  # 3 decimals
    out = capsys.readouterr().out
    assert out.count("triangulated") == 3 and "cam2: reprojection error 0.00 px" in out


def test_both_arms_from_one_clicks_file(tmp_path, rig, capsys):
    """`--arm both`: each arm solved from its own clicks, six joints in one init.json; a
    one-arm init of the same clicks refuses the other arm's joints as unknown."""
    cams, pose = rig
    left = pose + np.array([380.0, 30.0, 0.0])  # another arm beside it
    both = np.concatenate([pose, left])
    seq = _folder(tmp_path / "seq", cams)
    clicks = _clicks(tmp_path / "clicks.json", cams, both, names=joint_names("both"))
    assert main(["init", str(seq), "--pixels", str(clicks), "--arm", "both"]) == 0
    written = json.loads((seq / "init.json").read_text())
    assert list(written) == list(joint_names("both"))
    np.testing.assert_allclose(load_init(seq / "init.json", "both"), both, atol=2e-3)
    out = capsys.readouterr().out
    assert "left arm: cam2: reprojection error 0.00 px" in out and "right arm: " in out
    code = main(["init", str(seq), "--pixels", str(clicks), "--force"])
    assert code == 2 and "unknown joint 'left_shoulder'" in capsys.readouterr().err


def test_noisy_clicks_give_errors_the_size_of_the_noise(tmp_path, rig):
    """With 0.5 px click noise, the triangulated joints lie within a few mm: at 3.5-4.5 m
    and 690-870 px focal length a pixel spans 4-6.5 mm, and three views average the noise.
    Measured: the worst joint of a pose is 7.25 mm at most over seeds 0-19 (median 4.4 mm,
    largest 8.2 mm over seeds 0-199); bound 10 mm."""
    cams, pose = rig
    seq = _folder(tmp_path / "seq", cams)
    worst = 0.0
    for seed in range(20):
        clicks = _clicks(tmp_path / "c.json", cams, pose, 0.5, np.random.default_rng(seed))
        assert main(["init", str(seq), "--pixels", str(clicks), "--force"]) == 0
        worst = max(worst, np.linalg.norm(load_init(seq / "init.json") - pose, axis=1).max())
    assert worst < 10.0


def test_one_view_on_the_rays_and_the_bone_spheres(tmp_path, rig, capsys):
    cams, pose = rig
    cam = cams[0]
    seq = _folder(tmp_path / "seq", [cam])
    clicks = _clicks(tmp_path / "clicks.json", [cam], pose)
    bones = [np.linalg.norm(pose[1] - pose[0]), np.linalg.norm(pose[2] - pose[1])]
    distance = np.linalg.norm(pose[0] - centre(cam))
    # which meeting of each ray with its sphere the truth is
    branch = []
    for j in (1, 2):
        origin = centre(cam)
        direction = (pose[j] - origin) / np.linalg.norm(pose[j] - origin)
        near, far, gap = ray_sphere(origin, direction, pose[j - 1], bones[j - 1])
        assert gap == 0 and near < far
        s = np.linalg.norm(pose[j] - origin)
        branch.append("near" if abs(s - near) < abs(s - far) else "far")
    argv = ["init", str(seq), "--pixels", str(clicks), "--shoulder-distance", f"{distance:.6f}"]
    argv += ["--bones", f"{bones[0]:.6f},{bones[1]:.6f}"]
    assert main(argv + ["--elbow", branch[0], "--wrist", branch[1]]) == 0
    np.testing.assert_allclose(load_init(seq / "init.json"), pose, atol=5e-3)
    other = {"near": "far", "far": "near"}[branch[0]]
    assert main(argv + ["--elbow", other, "--wrist", branch[1], "--force"]) == 0
    flipped = load_init(seq / "init.json")
    # the other branch: same pixels, same bone lengths, a different elbow
    assert np.linalg.norm(flipped[1] - pose[1]) > 10.0
    np.testing.assert_allclose(np.linalg.norm(flipped[1] - flipped[0]), bones[0], rtol=1e-4)
    uv, _ = project_points(cam, flipped)
    uv0, _ = project_points(cam, pose)
    np.testing.assert_allclose(uv, uv0, atol=0.01)
    # the wrist's other branch: the same elbow, another wrist on its sphere, the same pixels
    wrist_other = {"near": "far", "far": "near"}[branch[1]]
    assert main(argv + ["--elbow", branch[0], "--wrist", wrist_other, "--force"]) == 0
    moved = load_init(seq / "init.json")
    np.testing.assert_allclose(moved[:2], pose[:2], atol=5e-3)
    assert np.linalg.norm(moved[2] - pose[2]) > 10.0
    np.testing.assert_allclose(np.linalg.norm(moved[2] - moved[1]), bones[1], rtol=1e-4)
    np.testing.assert_allclose(project_points(cam, moved)[0], uv0, atol=0.01)
    # without either flag both take the meeting nearer the camera
    assert main([*argv, "--force"]) == 0
    default = load_init(seq / "init.json")
    assert main(argv + ["--elbow", "near", "--wrist", "near", "--force"]) == 0
    np.testing.assert_array_equal(default, load_init(seq / "init.json"))
    for j in (1, 2):  # each joint at the nearer of its ray's two meetings with its sphere
        origin = centre(cam)
        direction = (default[j] - origin) / np.linalg.norm(default[j] - origin)
        near, far, _ = ray_sphere(origin, direction, default[j - 1], bones[j - 1])
        assert np.linalg.norm(default[j] - origin) == pytest.approx(near, abs=1e-2) and near < far
    capsys.readouterr()


def _refused(capsys, argv, text):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and text in err and "Traceback" not in err, err


def test_inconsistent_clicks_are_refused(tmp_path, rig, capsys):
    cams, pose = rig
    seq = _folder(tmp_path / "seq", [cams[0]])
    clicks = _clicks(tmp_path / "clicks.json", [cams[0]], pose)
    base = ["init", str(seq), "--pixels", str(clicks)]
    _refused(capsys, base, "--shoulder-distance")
    _refused(
        capsys,
        base + ["--shoulder-distance", "4000", "--bones", "60,60"],
        "misses the 60 mm sphere",
    )
    data = json.loads(clicks.read_text())
    data["cam0"]["right_wrist"] = [900.0, 10.0]
    clicks.write_text(json.dumps(data))
    _refused(capsys, base + ["--shoulder-distance", "4000"], "outside the 640x480 image")
    data["cam1"] = data.pop("cam0")
    clicks.write_text(json.dumps(data))
    _refused(capsys, base, "no view 'cam1'")
    clicks.write_text(json.dumps({"cam0": {"right_shoulder": [1, 2]}}))
    _refused(capsys, base + ["--shoulder-distance", "4000"], "right_elbow is not given")
    _refused(capsys, base + ["--bones", "300"], "--bones")
    assert not (seq / "init.json").exists()  # nothing written by any of these
    (seq / "init.json").write_text("{}")
    _clicks(clicks, [cams[0]], pose)
    _refused(capsys, base + ["--shoulder-distance", "4000"], "exists; give --force")
    assert (seq / "init.json").read_text() == "{}"
