"""The torso as the root: its kinematics against OpenCV's Rodrigues and a loop, its points
from init.json, its settings, and tracking with it end to end."""

import json

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import hard_histogram_loop

import hjm_jax as hjm
from hjm_jax.body.torso import place, rotation_matrix, torso_frame
from hjm_jax.data.files import torso_from_init
from hjm_jax.joints import joint_names


def rotation_vectors():
    rng = np.random.default_rng(0)
    big = rng.normal(size=(20, 3)) * rng.uniform(0.1, 3.0, (20, 1))
    small = rng.normal(size=(5, 3)) * 1e-5  # the series branch near 0
    return np.concatenate([big, small, np.zeros((1, 3)), [[np.pi - 1e-3, 0.0, 0.0]]])


@pytest.mark.parametrize("w", list(rotation_vectors()))
def test_rotation_matrix_against_opencv_rodrigues(w):
    want, _ = cv2.Rodrigues(np.asarray(w, np.float64))
    got = np.asarray(jax.jit(rotation_matrix)(jnp.asarray(w, jnp.float32)), np.float64)
    np.testing.assert_allclose(got, want, atol=2e-6)
    np.testing.assert_allclose(got @ got.T, np.eye(3), atol=2e-6)


def test_rotation_matrix_is_smooth_at_zero():
    """Its gradient at and near 0 is finite and equals the skew matrix's (dR/dw at 0)."""
    for w in (np.zeros(3), np.full(3, 1e-6)):
        jac = jax.jacfwd(rotation_matrix)(jnp.asarray(w, jnp.float32))
        assert np.all(np.isfinite(np.asarray(jac)))
        e = np.eye(3)
        for k in range(3):
            skew = np.cross(e[k], e)  # [e_k]x applied to each basis vector, as columns
            np.testing.assert_allclose(np.asarray(jac)[..., k], skew.T, atol=1e-5)


def test_place_against_a_loop():
    """World points `c + R(w) local` for every particle, vmapped, against a float64 loop
    through cv2.Rodrigues; the pose at frame 0 (c0, 0) gives back the given points."""
    rng = np.random.default_rng(1)
    points = rng.normal(size=(4, 3)) * 200 + [0, 0, 1400]
    known = np.array([True, True, False, True])
    c0, local = torso_frame(points, known, np)
    np.testing.assert_allclose(c0, points[known].mean(0))
    assert np.all(local[~known] == 0)
    poses = np.concatenate([rng.normal(size=(16, 3)) * 300, rng.normal(size=(16, 3))], 1)
    got = jax.jit(jax.vmap(place, (0, None)))(
        jnp.asarray(poses, jnp.float32), jnp.asarray(local, jnp.float32)
    )
    for pose, g in zip(poses, np.asarray(got), strict=True):
        rot, _ = cv2.Rodrigues(pose[3:])
        want = [pose[:3] + rot @ p for p in local]
        np.testing.assert_allclose(g, want, atol=0.05)  # mm, float32 at metre scale
    start = np.concatenate([c0, np.zeros(3)])
    back = place(jnp.asarray(start, jnp.float32), jnp.asarray(local, jnp.float32))
    np.testing.assert_allclose(np.asarray(back)[known], points[known], atol=0.01)


def test_torso_points_from_init():
    arm = {n: [100.0 * i, 0.0, 1400.0 - 50 * i] for i, n in enumerate(joint_names("right"))}
    points, known = torso_from_init(arm, "right")
    np.testing.assert_array_equal(known, [True, False, False, False])
    np.testing.assert_array_equal(points[0], arm["right_shoulder"])
    body = {**arm, "neck": [-150.0, 0.0, 1450.0], "pelvis": [-150.0, 0.0, 900.0]}
    points, known = torso_from_init(body, "right")
    np.testing.assert_array_equal(known, [True, False, True, True])
    np.testing.assert_array_equal(points[3], body["pelvis"])
    # with one arm the other arm's shoulder is the torso's second shoulder
    points, known = torso_from_init({**body, "left_shoulder": [-300.0, 0, 1400]}, "right")
    np.testing.assert_array_equal(known, [True, True, True, True])
    left = {n.replace("right", "left"): v for n, v in arm.items()}
    points, known = torso_from_init({**left, "right_shoulder": [300.0, 0, 1400]}, "left")
    np.testing.assert_array_equal(points[:2], [left["left_shoulder"], [300.0, 0, 1400]])
    # both arms: the right shoulder, then the left
    both = {**arm, **{k: [v[0] - 400, v[1], v[2]] for k, v in left.items()}}
    points, known = torso_from_init(both, "both")
    np.testing.assert_array_equal(known, [True, True, False, False])
    np.testing.assert_array_equal(points[1], both["left_shoulder"])
    for bad, message in (
        ({**arm, "neck": "up"}, "neck must be three numbers"),
        ({**arm, "neck": [1.0, 2.0]}, "neck must be three finite numbers"),
        ({**arm, "pelvis": [0.0, float("nan"), 1.0]}, "pelvis must be three finite"),
        ({**arm, "neck": arm["right_shoulder"]}, "coincides with the shoulder"),
    ):
        with pytest.raises(hjm.InputError, match=message):
            torso_from_init(bad, "right")


def test_torso_settings_are_checked():
    for bad in (
        dict(use="always"),
        dict(position_std=0.0),
        dict(shrug_std=-1.0),
        dict(velocity_gain=1.5),
        dict(body_weight=-1.0),
    ):
        with pytest.raises(hjm.InputError, match="settings.torso"):
            hjm.Settings(torso=hjm.Torso(**bad)).validate()


def body_points(truth_both: np.ndarray) -> dict[str, np.ndarray]:
    """The renderer's body about both arms (`complete_body`), (T, 3) per point."""
    from hjm_jax.scenes.render import complete_body

    return complete_body({n: truth_both[:, j] for j, n in enumerate(joint_names("both"))})


@pytest.fixture(scope="module")
def torso_start():
    """Both arms swinging (`rendered_both_arms`), init.json with the neck and pelvis, and the
    torso program's scene and state at frame 0."""
    from helpers import rendered_both_arms

    from hjm_jax.arm.projection import on_device, stack
    from hjm_jax.joints import chain
    from hjm_jax.tracking import programs

    frames, cam, truth = rendered_both_arms(4, seed=0)
    body = body_points(truth)
    init = {n: truth[0, j].tolist() for j, n in enumerate(joint_names("both"))}
    init.update(neck=body["neck"][0].tolist(), pelvis=body["pelvis"][0].tolist())
    seq = hjm.Sequence.from_arrays(frames, cam, init, arm="both")
    settings = hjm.Settings(torso=hjm.Torso(use="auto")).validate()
    static = programs.Static(
        settings.static(), "hjm", chain("tracked"), 64, False, 2, False, torso=True
    )
    chunks = seq.packed_chunks(1)
    packed = [next(chunks)[1][0], next(chunks)[1][0]]  # frames 0 and 1
    scene, state = programs.start_jit(
        packed[0],
        stack(seq.cameras),
        seq.init.astype(np.float32),
        on_device(seq.view_weights),
        settings.traced(),
        torso=tuple(map(on_device, seq.torso_points())),
        static=static,
    )
    return dict(
        frames=frames,
        cam=cam,
        seq=seq,
        settings=settings,
        static=static,
        packed=packed,
        scene=scene,
        state=state,
    )


def body_reference(cam, image, points, width, bins):
    """The body rectangle's histogram at torso points (4, 3): projected by
    cv2.projectPoints, sampled in a loop."""
    from hjm_jax.arm.appearance import rectangle_points
    from hjm_jax.data.calibration import project_points

    uv, _ = project_points(cam, points[2:])
    depth = (points[2:] @ np.asarray(cam.R).T + np.ravel(cam.t))[:, 2].mean()
    height = width * np.asarray(cam.K)[0, 0] / depth
    xs, ys, w = (
        np.asarray(a, np.float64)
        for a in rectangle_points(
            jnp.asarray(uv[0], jnp.float32),
            jnp.asarray(uv[1], jnp.float32),
            height=height,
            n_along=12,
            n_across=6,
        )
    )
    return hard_histogram_loop(image, xs, ys, w, bins)


def test_the_torso_likelihood_against_a_loop(torso_start):
    """The torso's factor for a cloud of poses: the body rectangle (its histogram by a loop
    over samples, the projection by OpenCV, the Bhattacharyya coefficient in float64) plus
    each arm's shoulder factor at the shoulder the pose carries (the arm model's own, which
    its tests check)."""
    from hjm_jax.arm.model import ArmModel, Observation
    from hjm_jax.filters.base import JointContext
    from hjm_jax.tracking import programs

    t = torso_start
    s, static, scene, state = t["settings"], t["static"], t["scene"], t["state"]
    obs = Observation(jnp.asarray(t["packed"][1]))
    model = programs.torso_model(scene, state.arms, static, obs)
    rng = np.random.default_rng(3)
    start = np.asarray(scene.torso.start, np.float64)
    x = start + np.concatenate([rng.normal(0, 40, (12, 3)), rng.normal(0, 0.1, (12, 3))], 1)
    x[0] = start
    ctx = JointContext(0, state.torso.estimates, None, None, state.torso.model_state, obs, True)
    got = jax.jit(lambda x: model.score(ctx, x))(jnp.asarray(x, jnp.float32))

    local = np.asarray(scene.torso.local, np.float64)
    cam, frames, torso = t["cam"], t["frames"], s.torso

    def bhattacharyya(p, q):
        return np.sum(np.sqrt(p * q))

    ref = body_reference(cam, frames[0], start[:3] + local, torso.width, 8)
    np.testing.assert_allclose(np.asarray(scene.torso.reference)[0].sum(), 1.0, atol=1e-5)
    anchors = []
    want = []
    for pose in x:
        rot, _ = cv2.Rodrigues(pose[3:])
        points = pose[:3] + local @ rot.T
        anchors.append(points[:2])
        body = body_reference(cam, frames[1], points, torso.width, 8)
        cost = torso.body_weight * (1 - bhattacharyya(body, ref))
        want.append(-s.likelihood.scale * cost)
    anchors = np.asarray(anchors, np.float32)
    for arm in range(2):
        arm_scene = jax.tree.map(lambda a, arm=arm: a[arm], scene.arms)
        arm_state = jax.tree.map(lambda a, arm=arm: a[arm], state.arms)
        arm_model = ArmModel(arm_scene, s, static.chain)
        arm_ctx = JointContext(0, arm_state.estimates, None, None, arm_state.model_state, obs, True)
        want = np.add(want, np.asarray(arm_model.score(arm_ctx, anchors[:, arm]).log_likelihood))
    np.testing.assert_allclose(np.asarray(got.log_likelihood), want, rtol=1e-4, atol=0.05)
    assert np.ptp(want) > 10.0  # the poses differ in likelihood: the comparison has teeth


def turning_sequence(seed: int, frames: int = 48):
    """`rendered_turning_body` as a both-arm sequence whose init.json holds the neck and
    pelvis: (sequence, camera, body)."""
    from helpers import rendered_turning_body

    video, cam, body = rendered_turning_body(frames, seed)
    truth = np.stack([body[n] for n in joint_names("both")], 1)
    init = {n: truth[0, j].tolist() for j, n in enumerate(joint_names("both"))}
    init.update(neck=body["neck"][0].tolist(), pelvis=body["pelvis"][0].tolist())
    return hjm.Sequence.from_arrays(video, cam, init, truth, arm="both"), cam, body


def test_both_arms_on_a_turning_torso():
    """Both arms swinging on a body that turns 25 degrees each way and steps 200 mm aside,
    tracked with the torso as the root (N = 100, tracker seed 0, rendering seeds 0-2): each
    joint within 12 px mean and each shoulder within 6 px, and the shoulders' distance
    apart, which the torso holds, off by at most 50 mm in any frame. Measured first on
    seeds 101-106: joints at most 8.5 px, shoulders 0.8-4.3 px, the distance 7-34 mm (free
    shoulders: 12-114 mm; the do-nothing track 12-40 px). The track's info holds the torso's
    points: at frame 0 the given ones, the neck within 4 px (measured on seeds 101-106:
    1.1-2.3 px, the do-nothing track 14.6), each arm's shoulder within 75 mm (three times
    `shrug_std`) of its place on the torso (measured: at most 29 mm in a coordinate). The
    second and third sequences, of the same shapes, compile nothing."""
    from helpers import count_compiles

    from hjm_jax.data.calibration import project_points

    settings = hjm.Settings(torso=hjm.Torso(use="auto"))
    for seed in range(3):
        seq, cam, body = turning_sequence(seed)
        with count_compiles() as compiled:
            track = hjm.track(seq, particles=100, settings=settings)
        if seed > 0:
            assert compiled[0] == 0, compiled[0]
        got, truth = track.joints, seq.truth
        px = np.linalg.norm(project_points(cam, got)[0] - project_points(cam, truth)[0], axis=-1)
        px = px[1:].mean(0)
        assert px.max() < 12.0 and px[[0, 3]].max() < 6.0, (seed, px)
        apart = np.linalg.norm(got[:, 0] - got[:, 3], axis=-1)
        want = np.linalg.norm(truth[:, 0] - truth[:, 3], axis=-1)
        assert np.abs(apart - want)[1:].max() < 50.0, (seed, np.abs(apart - want).max())
        names, torso = track.info["torso_points"], track.info["torso"]
        assert names == ["right_shoulder", "left_shoulder", "neck", "pelvis"]
        np.testing.assert_allclose(torso[0], seq.torso_points()[0])
        neck = project_points(cam, torso[:, 2])[0] - project_points(cam, body["neck"])[0]
        assert np.linalg.norm(neck, axis=-1)[1:].mean() < 4.0, seed
        offset = np.linalg.norm(torso[:, :2] - got[:, [0, 3]], axis=-1)
        assert offset.max() < 75.0, (seed, offset.max())


def test_the_torso_from_the_command_line(tmp_path, capsys):
    """`hjm track --config` with `[torso] use = "auto"` on a folder whose init.json holds
    the neck and pelvis gives the library's track; `hjm batch` the same; `--smooth` with it
    is refused in one line, exit 2, nothing written."""
    from helpers import rendered_turning_body
    from test_io import make_folder

    from hjm_jax.app.cli import main
    from hjm_jax.data.files import read_joint_csv

    frames, cam, body = rendered_turning_body(12, 7)
    truth = np.stack([body[n] for n in joint_names("both")], 1)
    folder = make_folder(tmp_path / "seq", frames, cam, truth, arm="both")
    init = json.loads((folder / "init.json").read_text())
    init.update(neck=body["neck"][0].tolist(), pelvis=body["pelvis"][0].tolist())
    (folder / "init.json").write_text(json.dumps(init))
    config = tmp_path / "torso.toml"
    config.write_text('[torso]\nuse = "auto"\n')
    out = tmp_path / "t.csv"
    common = ["--arm", "both", "--particles", "50", "--config", str(config)]
    assert main(["track", str(folder), "--out", str(out), *common]) == 0
    settings = hjm.Settings(torso=hjm.Torso(use="auto"))
    loaded = hjm.load_sequence(folder, arm="both")
    want = hjm.track(loaded, particles=50, settings=settings).joints
    np.testing.assert_allclose(read_joint_csv(out, "both"), want, atol=1e-3)
    free = hjm.track(loaded, particles=50).joints
    assert np.abs(free - want).max() > 1.0  # the torso changed the track
    batch = tmp_path / "batch"
    assert main(["batch", str(folder), "--out", str(batch), *common]) == 0
    np.testing.assert_allclose(read_joint_csv(batch / "seq.csv", "both"), want, atol=1e-3)
    capsys.readouterr()
    smooth = tmp_path / "s.csv"
    assert main(["track", str(folder), "--out", str(smooth), *common, "--smooth"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "torso" in err, err
    assert not smooth.exists()
