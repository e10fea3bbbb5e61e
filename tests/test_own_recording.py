"""The README's "Your own recording", end to end: boards filmed by two cameras, `hjm
calibrate`, the recording's videos beside the calibrated cameras, clicked joints, `hjm init`,
`hjm track` with an overlay. The track, seen through the calibrated cameras, lands where the
truth does through the true ones, about as well as tracking with the true cameras."""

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
    # 5. track, with an overlay
    opts = ["--particles", "100", "--seed", "0"]
    assert (
        main(
            [
                "track",
                str(seq),
                "--out",
                str(tmp_path / "own.csv"),
                "--overlay",
                str(tmp_path / "own.mp4"),
                *opts,
            ]
        )
        == 0
    )
    assert (tmp_path / "own.mp4").stat().st_size > 0
    assert main(["track", str(true_seq), "--out", str(tmp_path / "true.csv"), *opts]) == 0
    capsys.readouterr()
    own = _image_error(read_joint_csv(tmp_path / "own.csv"), cams, truth, true_cams)
    reference = _image_error(read_joint_csv(tmp_path / "true.csv"), true_cams, truth, true_cams)
    # Measured over filter seeds 0-3 (elbow, wrist): calibrated 3.1-3.5 / 3.0-4.2 px, true
    # cameras 2.5-3.0 / 3.8-4.1 px, a gap of at most 1.03 px; the do-nothing track 5.8 /
    # 19.0 px. Bounds: the wrist under 6 px, and either joint within 2 px of the true cameras'.
    assert own[1] < 6.0, own
    assert np.all(own < reference + 2.0), (own, reference)
