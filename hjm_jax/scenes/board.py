"""Calibration boards rendered through known cameras: the reference `hjm calibrate` is tested
and measured against (tests/test_calibrate.py, benchmarks/calibration.py).

Each pixel is traced back through the camera (distortion inverted, skew honoured) to the
board's plane and coloured by the checker there, supersampled for antialiasing, so the
images carry exactly the distortion the camera's model says.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hjm_jax.data.calibration import Board, Camera, rodrigues
from hjm_jax.data.geometry import normalised
from hjm_jax.scenes.synth import look_at


def pixel_rays(camera: Camera, supersample: int = 3) -> np.ndarray:
    """(H * s * W * s, 3) camera-frame directions `[x, y, 1]` of `supersample`^2 points per
    pixel (the same for every frame of a camera: computed once)."""
    w, h = camera.size
    s = supersample
    grid = (np.mgrid[0 : h * s, 0 : w * s].astype(np.float64) + 0.5) / s - 0.5
    uv = np.stack([grid[1], grid[0]], -1).reshape(-1, 2)
    xy = normalised(camera, uv, iterations=20)
    return np.concatenate([xy, np.ones((xy.shape[0], 1))], 1)


def render(
    camera: Camera,
    board: Board,
    R: np.ndarray,
    t: np.ndarray,
    supersample: int = 3,
    rays: np.ndarray | None = None,
) -> np.ndarray:
    """(H, W, 3) uint8 RGB: the board at pose (R, t) (board -> camera), over a grey floor;
    `rays` from `pixel_rays(camera, supersample)` when rendering many frames."""
    w, h = camera.size
    s = supersample
    d = pixel_rays(camera, s) if rays is None else rays
    n = R[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = (n @ t) / (d @ n)
    local = (d * depth[:, None] - t) @ R  # R^T (X_c - t), row-wise
    sq = board.square
    x, y = local[:, 0] / sq + 1.0, local[:, 1] / sq + 1.0  # squares from the board's corner
    on = (depth > 0) & (x >= -0.6) & (x <= board.cols + 1.6) & (y >= -0.6) & (y <= board.rows + 1.6)
    squares = (x >= 0) & (x < board.cols + 1) & (y >= 0) & (y < board.rows + 1)
    black = squares & ((np.floor(x) + np.floor(y)) % 2 == 0)
    value = np.where(on, np.where(black, 25.0, 235.0), 110.0)
    img = value.reshape(h, s, w, s).mean(axis=(1, 3))
    return np.repeat(np.clip(img, 0, 255).round().astype(np.uint8)[..., None], 3, axis=2)


def rig(views: int, rng: np.random.Generator, width: int = 640, height: int = 480) -> list[Camera]:
    """`views` cameras 1.3-1.8 m from the origin, 35 degrees apart, looking at it; zero skew
    (OpenCV's calibration does not estimate one), distortion on."""
    cams = []
    for v in range(views):
        side = (-1) ** v * ((v + 1) // 2)
        azimuth = np.deg2rad(35.0 * side + rng.uniform(-5, 5))
        far = rng.uniform(1300.0, 1800.0)
        position = far * np.array([np.sin(azimuth), -np.cos(azimuth), 0.0])
        position[2] = rng.uniform(-200.0, 200.0)
        Rw = look_at(position, np.zeros(3))
        f = rng.uniform(550.0, 750.0) * width / 640.0
        K = np.array(
            [
                [f, 0.0, width / 2 + rng.uniform(-10, 10)],
                [0.0, f * rng.uniform(0.99, 1.01), height / 2 + rng.uniform(-10, 10)],
                [0.0, 0.0, 1.0],
            ]
        )
        dist = np.array(
            [rng.uniform(-0.25, 0.05), rng.uniform(-0.05, 0.1), *rng.uniform(-2e-3, 2e-3, 2), 0.0]
        )
        cams.append(Camera(K, dist, Rw, -Rw @ position, width, height))
    return cams


def board_poses(
    board: Board, frames: int, rng: np.random.Generator, around: np.ndarray | None = None
) -> list[tuple]:
    """World poses (R, t) (board -> world) of a board waved around the origin (its centre
    within 450 mm across, 320 mm up or down, 250 mm nearer or farther: into the images'
    corners), facing -y (the cameras), tilted up to 40 degrees, turned in its plane up to 30.
    `around` moves the origin (e.g. to where a subject stands)."""
    centre = np.array([(board.cols - 1) / 2, (board.rows - 1) / 2, 0.0]) * board.square
    poses = []
    facing = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # board z -> +y
    for _ in range(frames):
        tilt = rodrigues(np.deg2rad(np.r_[rng.uniform(-40, 40, 2), rng.uniform(-30, 30)]))
        R = facing @ tilt
        offset = rng.uniform([-450, -250, -320], [450, 250, 320])
        if around is not None:
            offset = offset + around
        poses.append((R, offset - R @ centre))
    return poses


def camera_pose(camera: Camera, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Board -> camera from board -> world (R, t)."""
    return camera.R @ R, camera.R @ t + camera.t


def write_board_videos(
    folder: Path, cameras: list[Camera], board: Board, poses: list[tuple], supersample: int = 3
) -> list[Path]:
    """One folder of PNG frames per camera (`folder/camK/0.png`, ...): `hjm calibrate`'s input."""
    from hjm_jax.data.opencv import cv2

    out = []
    for k, cam in enumerate(cameras):
        d = folder / f"cam{k}"
        d.mkdir(parents=True, exist_ok=True)
        rays = pixel_rays(cam, supersample)
        for i, (R, t) in enumerate(poses):
            img = render(cam, board, *camera_pose(cam, R, t), supersample, rays)
            cv2.imwrite(str(d / f"{i}.png"), img[..., ::-1])
        out.append(d)
    return out


def calibration_errors(
    truth: list[Camera], found: list[Camera], board: Board, first_pose: tuple
) -> list[dict]:
    """How far calibrated cameras are from the cameras the boards were rendered through.

    Per camera: `intrinsics_px`, the largest pixel distance, over the central 80 % of the
    image, between where the true and the found intrinsics and distortion put the same
    ray; `rotation_deg` and `position_mm`, the camera's pose in the world the calibration
    chose (the board of `first_pose`, board -> true world, numbered from whichever of its
    four corners the detector started at), against the truth in that world.
    """
    w, h = truth[0].size
    u, v = np.meshgrid(np.linspace(0.1 * w, 0.9 * w, 17), np.linspace(0.1 * h, 0.9 * h, 13))
    grid = np.stack([u.ravel(), v.ravel()], 1)
    # The world each corner numbering defines: board frames turned about the grid's centre.
    span = np.array([(board.cols - 1) * board.square, (board.rows - 1) * board.square, 0.0])
    flips = [np.diag(d) for d in ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1))]
    worlds = []
    for F in flips:
        offset = 0.5 * span - F @ (0.5 * span)
        R, t = first_pose[0] @ F, first_pose[0] @ offset + first_pose[1]  # numbered board -> world
        worlds.append((R, t))
    best = min(
        worlds,
        key=lambda wt: (
            np.linalg.norm(found[0].R - truth[0].R @ wt[0])
            + np.linalg.norm(found[0].t - (truth[0].R @ wt[1] + truth[0].t)) / 1000.0
        ),
    )
    out = []
    for c, e in zip(truth, found, strict=True):
        xy = normalised(c, grid)
        rays = np.concatenate([xy, np.ones((len(xy), 1))], 1)
        ident = Camera(e.K, e.dist, np.eye(3), np.zeros(3), *e.size)
        from hjm_jax.data.calibration import project_points

        uv, _ = project_points(ident, rays)
        R_true = c.R @ best[0]
        t_true = c.R @ best[1] + c.t
        cos = (np.trace(R_true.T @ np.asarray(e.R)) - 1.0) / 2.0
        centre_true, centre_found = -R_true.T @ t_true, -np.asarray(e.R).T @ np.asarray(e.t)
        out.append(
            {
                "intrinsics_px": float(np.linalg.norm(uv - grid, axis=1).max()),
                "rotation_deg": float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))),
                "position_mm": float(np.linalg.norm(centre_true - centre_found)),
            }
        )
    return out
