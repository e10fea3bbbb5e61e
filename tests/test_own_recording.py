"""The README's "Your own recording", end to end: boards filmed by two cameras, `hjm
calibrate`, the recording's videos beside the calibrated cameras, clicked joints, `hjm init`,
`hjm track` with an overlay. The track (three filter seeds), seen through the calibrated
cameras, lands where the truth does through the true ones, about as well as tracking with
the true cameras, and far nearer than holding frame 0's pose."""

import json
import shutil

import numpy as np

from hjm_jax.app.cli import main
from hjm_jax.data.calibration import project_points
from hjm_jax.data.camera_files import load_camera
from hjm_jax.data.files import read_joint_csv
from hjm_jax.joints import joint_names
from hjm_jax.scenes.board import Board, board_poses, write_board_videos

NAMES = joint_names("right")
SEEDS = (0, 1, 2)  # filter seeds; the bounds were measured on 10-13


def _image_error(track, cams, truth, true_cams):
    """Mean pixel distance, elbow and wrist over frames 1.., averaged over the views."""
    errs = []
    for c, tc in zip(cams, true_cams, strict=True):
        uv, _ = project_points(c, track[1:, 1:])
        uv_true, _ = project_points(tc, truth[1:, 1:])
        errs.append(np.linalg.norm(uv - uv_true, axis=-1).mean(0))
    return np.mean(errs, 0)  # (elbow, wrist)


def test_from_a_board_video_to_a_tracked_overlay(tmp_path, capsys):
    true_seq = tmp_path / "synth"
    assert (
        main(
            [
                "synth",
                "gesture",
                "--views",
                "2",
                "--frames",
                "40",
                "--seed",
                "4",
                "--out",
                str(true_seq),
            ]
        )
        == 0
    )
    true_cams = [load_camera(true_seq / f"cam{i}" / "camera.json") for i in range(2)]
    truth = read_joint_csv(true_seq / "truth.csv")
    # 1. film the board where the subject stands
    board = Board(9, 6, 60.0)
    rng = np.random.default_rng(0)
    poses = board_poses(board, 16, rng, around=truth[:, 0].mean(0))
    inputs = write_board_videos(tmp_path / "board", true_cams, board, poses, supersample=2)
    # 2. calibrate
    rig = tmp_path / "rig"
    assert (
        main(["calibrate", *map(str, inputs), "--board", "checkerboard:9x6:60", "--out", str(rig)])
        == 0
    )
    # 3. the sequence folder: the recording's videos beside the calibrated cameras
    seq = tmp_path / "seq"
    for i in range(2):
        (seq / f"cam{i}").mkdir(parents=True)
        shutil.copy(true_seq / f"cam{i}" / "video.mp4", seq / f"cam{i}" / "video.mp4")
        shutil.copy(rig / f"cam{i}" / "camera.json", seq / f"cam{i}" / "camera.json")
    cams = [load_camera(seq / f"cam{i}" / "camera.json") for i in range(2)]
    # 4. clicks: the true joints' pixels, rounded as a person clicking would
    clicks = {
        f"cam{i}": {
            n: np.round(project_points(c, truth[0])[0][j]).tolist() for j, n in enumerate(NAMES)
        }
        for i, c in enumerate(true_cams)
    }
    (tmp_path / "clicks.json").write_text(json.dumps(clicks))
    assert main(["init", str(seq), "--pixels", str(tmp_path / "clicks.json")]) == 0
    # 5. track, with an overlay; and again with other filter seeds, and with the true cameras
    still = np.broadcast_to(truth[:1], truth.shape)
    nothing = _image_error(still, true_cams, truth, true_cams)
    own, reference = [], []
    for seed in SEEDS:
        opts = ["--particles", "100", "--seed", str(seed)]
        overlay = ["--overlay", str(tmp_path / "own.mp4")] if seed == SEEDS[0] else []
        out = tmp_path / f"own{seed}.csv"
        assert main(["track", str(seq), "--out", str(out), *overlay, *opts]) == 0
        true_out = tmp_path / f"true{seed}.csv"
        assert main(["track", str(true_seq), "--out", str(true_out), *opts]) == 0
        own.append(_image_error(read_joint_csv(out), cams, truth, true_cams))
        reference.append(_image_error(read_joint_csv(true_out), true_cams, truth, true_cams))
    capsys.readouterr()
    assert (tmp_path / "own.mp4").stat().st_size > 0
    own, reference = np.array(own), np.array(reference)
    # Measured on filter seeds 10-13 (elbow, wrist): calibrated 2.74-2.94 / 2.27-3.03 px,
    # true cameras 2.32-3.29 / 3.06-3.81 px, calibrated less true at most +0.62 px (a mean of
    # +0.13 / -0.67); holding frame 0's pose 5.79 / 18.96 px, which fails every bound. Bounds,
    # about 1.5 times those: each seed's elbow under 0.75 and wrist under 0.25 of holding
    # frame 0's pose, and the calibrated cameras within 1 px of the true ones over the seeds.
    assert np.all(own[:, 0] < 0.75 * nothing[0]), (own, nothing)
    assert np.all(own[:, 1] < 0.25 * nothing[1]), (own, nothing)
    assert np.all(own.mean(0) < reference.mean(0) + 1.0), (own, reference)
