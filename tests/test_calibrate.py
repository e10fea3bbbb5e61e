"""`hjm calibrate` against boards rendered through known cameras (distortion on, skew 0)."""

import json

import numpy as np
import pytest

from hjm_jax.app.calibrate import find_corners, frame_source, renumberings
from hjm_jax.app.cli import main
from hjm_jax.data.calibration import project_points
from hjm_jax.data.camera_files import group_cameras, load_camera
from hjm_jax.data.opencv import cv2
from hjm_jax.scenes.board import (
    Board,
    board_poses,
    calibration_errors,
    camera_pose,
    pixel_rays,
    render,
    rig,
    write_board_videos,
)

BOARD = Board(9, 6, 60.0)


@pytest.fixture(scope="module")
def filmed(tmp_path_factory):
    """Two cameras filming 16 board poses (rendered once for the module)."""
    rng = np.random.default_rng(11)
    cams = rig(2, rng)
    poses = board_poses(BOARD, 16, rng)
    folder = tmp_path_factory.mktemp("boards")
    inputs = write_board_videos(folder, cams, BOARD, poses, supersample=2)
    return cams, poses, inputs


def _first_seen(folder) -> int:
    """The frame whose board is the calibration's world: the first one this input sees."""
    return min(find_corners(frame_source(folder), BOARD, 10**6))


def test_the_renderer_puts_corners_where_the_camera_projects_them():
    """The reference itself: detected corners of a rendered board sit on the projections of
    the board's corners (up to OpenCV's numbering)."""
    rng = np.random.default_rng(3)
    cam = rig(1, rng)[0]
    ((R, t),) = board_poses(BOARD, 1, rng)
    img = render(cam, BOARD, *camera_pose(cam, R, t), rays=pixel_rays(cam))
    ok, corners = cv2.findChessboardCorners(img[..., 0], (BOARD.cols, BOARD.rows))
    assert ok
    corners = cv2.cornerSubPix(
        img[..., 0], corners, (5, 5), (-1, -1), (cv2.TERM_CRITERIA_EPS + 1, 50, 1e-4)
    ).reshape(-1, 2)
    uv, _ = project_points(cam, BOARD.corners() @ R.T + t)
    err = min(np.abs(corners[o] - uv).max() for o in renumberings(BOARD))
    assert err < 0.25, err  # sub-pixel: measured 0.08 px


def test_two_cameras_are_recovered(filmed, tmp_path, capsys):
    """Measured (this rig and rigs 0-3 of benchmarks/calibration.py at 16 frames, 2x
    supersampling): intrinsics at most 1.55 px (the largest map difference over the central
    80 % of the image), rotation 0.11 deg, position 2.05 mm, RMS reprojection 0.2 px.
    Bounds about twice that: 3 px, 0.25 deg, 4 mm, 0.4 px."""
    cams, poses, inputs = filmed
    out = tmp_path / "calib"
    argv = ["calibrate", *map(str, inputs), "--board", "checkerboard:9x6:60", "--out", str(out)]
    assert main(argv + ["--format", "anipose"]) == 0
    found = [load_camera(out / f"cam{i}" / "camera.json") for i in range(2)]
    for e in calibration_errors(cams, found, BOARD, poses[_first_seen(inputs[0])]):
        assert e["intrinsics_px"] < 3.0 and e["rotation_deg"] < 0.25 and e["position_mm"] < 4.0, e
    report = json.loads((out / "calibration-report.json").read_text())["cameras"]
    assert len(report) == 2
    for r in report:
        assert 0 < r["reprojection_px"] < 0.4 and 8 <= r["frames_used"] <= 16
    group = group_cameras(out / "anipose" / "calibration.toml")
    assert [name for name, _ in group] == ["cam0", "cam1"]
    for (_, c), f in zip(group, found, strict=True):
        np.testing.assert_allclose(c.K, f.K)
        np.testing.assert_allclose(c.R, f.R, atol=1e-12)
    assert "0." in capsys.readouterr().out


def test_one_camera(filmed, tmp_path):
    cams, poses, inputs = filmed
    out = tmp_path / "one"
    argv = ["calibrate", str(inputs[1]), "--board", "checkerboard:9x6:60", "--out", str(out)]
    assert main(argv + ["--format", "opencv"]) == 0
    found = load_camera(out / "camera.json")
    e = calibration_errors([cams[1]], [found], BOARD, poses[_first_seen(inputs[1])])[0]
    assert e["intrinsics_px"] < 3.0 and e["rotation_deg"] < 0.25 and e["position_mm"] < 4.0, e
    yaml = load_camera(out / "opencv" / "cam0.yaml")
    np.testing.assert_allclose(yaml.K, found.K)


@pytest.mark.parametrize(
    "board, text",
    [
        ("checkerboard:9x9:60", "COLS != ROWS"),
        ("checkerboard:9-6:60", "must be checkerboard:COLSxROWS:SQUARE_MM"),
        ("charuco:9x6:60", "only checkerboard"),
        ("checkerboard:7x5:60", "board was found in 0 frames"),  # not this board
    ],
)
def test_bad_boards_are_refused(filmed, tmp_path, capsys, board, text):
    _, _, inputs = filmed
    out = tmp_path / "bad"
    assert main(["calibrate", str(inputs[0]), "--board", board, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and text in err, err
    assert not (out / "camera.json").exists()
