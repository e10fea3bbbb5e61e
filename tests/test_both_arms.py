"""Both arms in one run (`arm="both"`): six-joint files, each arm's step in the two-arm
program against that arm's own step, and tracking both arms end to end."""

import json

import jax
import numpy as np
import pytest
from helpers import both_arms_motion, rendered_both_arms
from test_io import make_folder

import hjm_jax as hjm
from hjm_jax.app.cli import main
from hjm_jax.arm.model import Observation
from hjm_jax.arm.projection import on_device, stack
from hjm_jax.data.calibration import project_points
from hjm_jax.data.files import csv_header, pose_from_init, read_joint_csv, write_joint_csv
from hjm_jax.data.keypoints import write_keypoints_csv
from hjm_jax.joints import chain, joint_names
from hjm_jax.settings import Settings
from hjm_jax.tracking import programs


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    """A rendered sequence of both arms swinging (40 frames, 320 x 240) with keypoints: each
    joint's projection, rounded to the pixel."""
    frames, cam, truth = rendered_both_arms(40, seed=0)
    px, _ = project_points(cam, truth)
    kp = np.concatenate([np.round(px), np.ones((*px.shape[:2], 1))], -1)  # (T, 6, 3)
    return frames, cam, truth, kp


def test_six_joint_files_round_trip_and_one_arm_reads_its_own(tmp_path):
    truth = both_arms_motion(5)
    path = tmp_path / "both.csv"
    write_joint_csv(path, truth, "both")
    header = path.read_text().splitlines()[0].split(",")
    assert header == csv_header("both")
    assert header[1:10] == csv_header("right")[1:] and header[10:] == csv_header("left")[1:]
    np.testing.assert_allclose(read_joint_csv(path, "both"), truth, atol=5e-4)
    # a one-arm read of a both-arm file takes that arm's columns
    np.testing.assert_allclose(read_joint_csv(path, "left"), truth[:, 3:], atol=5e-4)
    with pytest.raises(ValueError):
        write_joint_csv(tmp_path / "x.csv", truth[:, :3], "both")

    init = {n: list(p) for n, p in zip(joint_names("both"), truth[0], strict=True)}
    init["neck"] = [0.0, 0.0, 1500.0]  # a body point beside the arms is allowed
    np.testing.assert_array_equal(pose_from_init(init, "both"), truth[0])
    np.testing.assert_array_equal(pose_from_init(init, "left"), truth[0, 3:])
    del init["left_wrist"]
    with pytest.raises(hjm.InputError, match="missing joint 'left_wrist'"):
        pose_from_init(init, "both")
    coincide = truth[0].copy()
    coincide[5] = coincide[4]
    with pytest.raises(hjm.InputError, match="left_elbow and left_wrist coincide"):
        pose_from_init(coincide, "both")


def test_a_both_arm_folder_loads_as_both_or_as_either_arm(tmp_path, both):
    frames, cam, truth, kp = both
    folder = make_folder(tmp_path / "seq", frames[:6], cam, truth[:6], arm="both")
    arms = np.where(kp[:6, :, 2:] > 0, kp[:6], 0).reshape(6, 2, 3, 3)
    write_keypoints_csv(folder / "keypoints.csv", arms, "right")

    seq = hjm.load_sequence(folder, arm="both")
    assert seq.init.shape == (6, 3) and seq.truth.shape == (6, 6, 3)
    np.testing.assert_allclose(seq.truth, truth[:6], atol=5e-4)
    # detections as the arrays hold them: the right arm first, the left as "the other"
    np.testing.assert_allclose(seq.keypoints[0][:, 0], arms, atol=5e-3)
    left = hjm.load_sequence(folder, arm="left")
    np.testing.assert_allclose(left.truth, truth[:6, 3:], atol=5e-4)
    np.testing.assert_allclose(left.keypoints[0][:, 0], arms[:, ::-1], atol=5e-3)

    mem = hjm.Sequence.from_arrays(
        frames[:6], cam, truth[0], truth[:6], arm="both", keypoints=kp[:6]
    )
    np.testing.assert_allclose(mem.keypoints[0], seq.keypoints[0], atol=5e-3)
    with pytest.raises(hjm.InputError, match=r"truth must be \(T, 6, 3\)"):
        hjm.Sequence.from_arrays(frames[:6], cam, truth[0], truth[:6, :3], arm="both")
    with pytest.raises(hjm.InputError, match="arm: must be 'right', 'left' or 'both'"):
        hjm.load_sequence(folder, arm="middle")


def test_each_arm_steps_in_the_two_arm_program_as_it_would_alone(both):
    """The two-arm step (a map over the arms) against each arm's own filter step, one frame:
    the right arm with the frame's key and its detections as given, the left with
    `fold_in(key, 1)` and the arms of the detections swapped."""
    frames, cam, truth, kp = both
    seq = hjm.Sequence.from_arrays(frames[:2], cam, truth[0], arm="both", keypoints=kp[:2])
    chunks = seq.packed_chunks(1)
    _, first = next(chunks)
    _, second = next(chunks)
    settings = Settings()
    two = programs.Static(settings.static(), "hjm", chain("tracked"), 64, True, 2)
    one = two._replace(arms=1)
    start = [first[0], stack(seq.cameras)]
    weights = on_device(seq.view_weights)
    scenes, states = programs.start_jit(
        *start, seq.init.astype(np.float32), weights, settings.traced(), static=two
    )
    obs = Observation(second[0], seq.keypoint_chunk(1, 1)[0])
    key = jax.random.fold_in(jax.random.PRNGKey(5), 1)
    stepped, info = jax.jit(programs.step_arms, static_argnames="static")(
        key, states, obs, scenes=scenes, static=two
    )
    swapped = obs._replace(keypoints=np.flip(obs.keypoints, axis=-3))
    alone = []
    for arm, (arm_key, arm_obs) in enumerate([(key, obs), (jax.random.fold_in(key, 1), swapped)]):
        scene, state = programs.start_jit(
            *start,
            seq.init[3 * arm : 3 * arm + 3].astype(np.float32),
            weights,
            settings.traced(),
            static=one,
        )
        same_scene = jax.tree.map(
            lambda a, b, arm=arm: np.allclose(a[arm], b, atol=1e-5), scenes, scene
        )
        assert all(jax.tree.leaves(same_scene)), arm
        step = jax.jit(lambda k, s, o, scene=scene: programs.make_filter(scene, one).step(k, s, o))
        alone.append(step(arm_key, state, arm_obs))
        if arm == 1:  # control: the left arm reading the right arm's detections as its own
            wrong = step(arm_key, state, obs)[1]
    for arm, (state, arm_info) in enumerate(alone):
        np.testing.assert_allclose(stepped.estimates[arm], state.estimates, atol=1e-3)
        np.testing.assert_allclose(info.ess[arm], arm_info.ess, rtol=1e-3)
        np.testing.assert_allclose(
            info.max_log_likelihood[arm], arm_info.max_log_likelihood, rtol=1e-4, atol=1e-3
        )
    assert np.all(np.abs(wrong.max_log_likelihood - info.max_log_likelihood[1]) > 1.0)


def _pixel_errors(cam, joints, truth):
    """Mean pixel error per joint over frames 1.. (frame 0 is the given pose)."""
    px = lambda j: project_points(cam, j)[0]  # noqa: E731
    return np.linalg.norm(px(joints) - px(truth), axis=-1)[1:].mean(0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_both_arms_tracked_as_well_as_each_alone(seed):
    """Both arms at the defaults, images only: each joint within 4.5 px of the truth, and of
    what a track of that arm alone (the same seed) achieves within 1.5 px. Measured on seeds
    101-106: both-arm elbows and wrists 1.0-2.9 px (the do-nothing track 15-31 px), their
    difference from the arm alone at most 0.4 px; bounds 1.5 times the worst and more."""
    frames, cam, truth = rendered_both_arms(40, seed=seed)
    seq = hjm.Sequence.from_arrays(frames, cam, truth[0], truth, arm="both")
    result = hjm.track(seq)
    assert result.joints.shape == (40, 6, 3) and result.arm == "both"
    assert result.info["joints"] == list(joint_names("both"))
    assert result.info["ess"].shape == (40, 6)
    both = _pixel_errors(cam, result.joints, truth)
    alone = []
    for side, part in (("right", slice(0, 3)), ("left", slice(3, 6))):
        one = hjm.Sequence.from_arrays(frames, cam, truth[0, part], truth[:, part], arm=side)
        alone.append(_pixel_errors(cam, hjm.track(one).joints, truth[:, part]))
    assert np.all(both < 4.5), both
    assert np.all(np.abs(both - np.concatenate(alone)) < 1.5), (both, alone)


def test_track_and_eval_both_arms_from_the_command_line(tmp_path, both, capsys):
    frames, cam, truth, _ = both
    folder = make_folder(tmp_path / "seq", frames[:16], cam, truth[:16], arm="both")
    out, overlay = tmp_path / "track.csv", tmp_path / "overlay.mp4"
    argv = ["track", str(folder), "--arm", "both", "--out", str(out), "--overlay", str(overlay)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "left_wrist" in printed and "right_wrist" in printed  # the eval summary
    assert out.read_text().splitlines()[0].split(",") == csv_header("both")
    track = read_joint_csv(out, "both")
    assert track.shape == (16, 6, 3) and overlay.stat().st_size > 0
    assert main(["eval", str(out), str(folder / "truth.csv"), "--arm", "both", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert set(result) == set(joint_names("both"))
    errors = [result[n]["mean_3d"] for n in joint_names("both")]
    expected = np.linalg.norm(track[1:] - truth[1:16], axis=-1).mean(0)
    np.testing.assert_allclose(errors, expected, atol=1e-2)
    # a one-arm track of the same folder reads the right arm's joints of init.json
    assert main(["track", str(folder), "--out", str(tmp_path / "right.csv")]) == 0
    assert read_joint_csv(tmp_path / "right.csv").shape == (16, 3, 3)


def test_batch_of_both_arm_sequences(tmp_path, both, capsys):
    """`hjm batch --arm both`: six-joint tracks, each the track of `hjm track` on its folder
    alone (within 1 mm mean, SPEC), and a summary with both arms' columns."""
    frames, cam, truth, _ = both
    root = tmp_path / "root"
    for i, start in enumerate((0, 20)):
        part = slice(start, start + 16)
        make_folder(root / f"s{i}", frames[part], cam, truth[part], arm="both")
    out = tmp_path / "out"
    assert main(["batch", str(root), "--out", str(out), "--arm", "both"]) == 0
    alone = tmp_path / "alone.csv"
    assert main(["track", str(root / "s1"), "--arm", "both", "--out", str(alone)]) == 0
    batched = read_joint_csv(out / "s1.csv", "both")
    gap = np.linalg.norm(batched - read_joint_csv(alone, "both"), axis=-1).mean()
    assert batched.shape == (16, 6, 3) and gap < 1.0, gap
    header = (out / "hjm-batch-summary.csv").read_text().splitlines()[0].split(",")
    assert "left_wrist_mean_3d" in header and "left_wrist_mean_z" in header
    rows = (out / "hjm-batch-summary.csv").read_text().splitlines()[1:]
    assert len(rows) == 3 and all(len(r.split(",")) == len(header) for r in rows)
