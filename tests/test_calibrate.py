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


def degrade_boards(inputs, cams, board, poses, rng, hidden=(2, 7, 12)):
    """The rendered board frames as a poor recording gives them, in place: blurred (a 1 px
    std Gaussian), noisy (4 grey levels std), JPEG at quality 60 (the PNGs replaced), and
    in frames `hidden` the board partly out of sight (a grey block over the half of its
    projection nearer the image's left)."""
    for folder, cam in zip(inputs, cams, strict=True):
        for i, (R, t) in enumerate(poses):
            png = folder / f"{i}.png"
            img = cv2.imread(str(png)).astype(np.float32)
            img = cv2.GaussianBlur(img, (0, 0), 1.0) + rng.normal(0.0, 4.0, img.shape)
            img = np.clip(np.round(img), 0, 255).astype(np.uint8)
            if i in hidden:
                uv, _ = project_points(cam, board.corners() @ R.T + t)
                lo, hi = np.floor(uv.min(0)).astype(int), np.ceil(uv.max(0)).astype(int)
                mid = (lo[0] + hi[0]) // 2
                img[max(lo[1] - 20, 0) : hi[1] + 20, max(lo[0] - 20, 0) : mid] = 128
            cv2.imwrite(str(folder / f"{i}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 60])
            png.unlink()


def _first_seen(folder) -> int:
    """The frame whose board is the calibration's world: the first one this input sees."""
    source = frame_source(folder)
    return min(find_corners(source, BOARD, source.num_frames))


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


def test_two_cameras_from_degraded_boards(tmp_path):
    """A rig the bounds were not measured on (seed 29), its board frames blurred, noisy,
    JPEG-compressed and in three frames half hidden (`degrade_boards`). Measured on rigs
    101-104 degraded alike (16 poses): intrinsics at most 6.5 px, rotation 0.45 deg,
    position 3.5 mm, RMS reprojection 0.28 px, 6-13 frames used. Bounds about twice the
    worst: 12 px, 0.9 deg, 7 mm, 0.6 px."""
    rng = np.random.default_rng(29)
    cams = rig(2, rng)
    poses = board_poses(BOARD, 16, rng)
    inputs = write_board_videos(tmp_path / "boards", cams, BOARD, poses, supersample=1)
    degrade_boards(inputs, cams, BOARD, poses, np.random.default_rng(1029))
    assert not any(p.suffix == ".png" for p in inputs[0].iterdir())
    out = tmp_path / "calib"
    argv = ["calibrate", *map(str, inputs), "--board", "checkerboard:9x6:60", "--out", str(out)]
    assert main(argv) == 0
    found = [load_camera(out / f"cam{i}" / "camera.json") for i in range(2)]
    for e in calibration_errors(cams, found, BOARD, poses[_first_seen(inputs[0])]):
        assert e["intrinsics_px"] < 12.0 and e["rotation_deg"] < 0.9 and e["position_mm"] < 7.0, e
    report = json.loads((out / "calibration-report.json").read_text())["cameras"]
    for r in report:
        assert 0 < r["reprojection_px"] < 0.6 and r["frames_used"] < 16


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
