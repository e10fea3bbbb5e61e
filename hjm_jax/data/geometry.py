"""Multi-view geometry at the edge, in NumPy (float64): rays through pixels, triangulation,
ray-sphere meetings and reprojection errors, in SPEC's camera convention (skew honoured)."""

from __future__ import annotations

import numpy as np

from hjm_jax.data.calibration import Camera, project_points


def normalised(camera: Camera, uv: np.ndarray, iterations: int = 50) -> np.ndarray:
    """Undistorted normalised coordinates (..., 2) of pixels (..., 2): skew and K undone,
    then the distortion inverted by fixed-point iteration (as cv2.undistortPoints, run to
    convergence)."""
    uv = np.asarray(uv, np.float64)
    K, dist = np.asarray(camera.K, np.float64), np.asarray(camera.dist, np.float64)
    yd = (uv[..., 1] - K[1, 2]) / K[1, 1]
    xd = (uv[..., 0] - K[0, 2] - K[0, 1] * yd) / K[0, 0]
    return np.stack(undistort_normalised(xd, yd, dist, iterations), axis=-1)


def undistort_normalised(
    xd: np.ndarray, yd: np.ndarray, dist: np.ndarray, iterations: int = 40
) -> tuple[np.ndarray, np.ndarray]:
    """Invert OpenCV's distortion on normalised coordinates by fixed-point iteration, as
    cv2.undistortPoints does (written out because its signature differs across versions)."""
    k1, k2, p1, p2, k3 = dist
    x, y = np.array(xd, np.float64), np.array(yd, np.float64)
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        x, y = (xd - dx) / radial, (yd - dy) / radial
    return x, y


def centre(camera: Camera) -> np.ndarray:
    """The camera centre in world mm, `-Rᵀ t`."""
    return -np.asarray(camera.R, np.float64).T @ np.asarray(camera.t, np.float64)


def ray(camera: Camera, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The camera centre and the unit world direction of the ray through pixel `uv` (2,)."""
    x, y = normalised(camera, uv)
    d = np.asarray(camera.R, np.float64).T @ np.array([x, y, 1.0])
    return centre(camera), d / np.linalg.norm(d)


def reproject(camera: Camera, point: np.ndarray) -> np.ndarray:
    """Pixel (2,) of a world point (3,)."""
    uv, _ = project_points(_f64(camera), np.asarray(point, np.float64)[None])
    return uv[0]


def triangulate(cameras: list[Camera], pixels: list[np.ndarray], steps: int = 10) -> np.ndarray:
    """The world point seen at `pixels[i]` in `cameras[i]` (two or more views): the linear
    (DLT) solution on undistorted coordinates, refined by Gauss-Newton on the pixel error."""
    rows = []
    for cam, uv in zip(cameras, pixels, strict=True):
        x, y = normalised(cam, uv)
        P = np.hstack([np.asarray(cam.R, np.float64), np.asarray(cam.t, np.float64)[:, None]])
        rows += [x * P[2] - P[0], y * P[2] - P[1]]
    _, _, vt = np.linalg.svd(np.asarray(rows))
    X = vt[-1, :3] / vt[-1, 3]

    def residual(point):
        return np.concatenate(
            [reproject(c, point) - uv for c, uv in zip(cameras, pixels, strict=True)]
        )

    for _ in range(steps):
        r = residual(X)
        h = 1e-3
        J = np.stack([(residual(X + h * e) - residual(X - h * e)) / (2 * h) for e in np.eye(3)], 1)
        delta = np.linalg.lstsq(J, -r, rcond=None)[0]
        X = X + delta
        if np.linalg.norm(delta) < 1e-6:
            break
    return X


def ray_sphere(
    origin: np.ndarray, direction: np.ndarray, centre_: np.ndarray, radius: float
) -> tuple[float, float, float]:
    """Distances along a unit ray to its two meetings with a sphere (near, far), and the gap
    (mm) by which it misses the sphere (0 when it meets it)."""
    oc = origin - centre_
    b = float(direction @ oc)
    disc = b * b - (float(oc @ oc) - radius * radius)
    if disc < 0:
        closest = float(np.linalg.norm(oc - b * direction))  # at distance -b along the ray
        return -b, -b, max(closest - radius, 0.0)
    root = float(np.sqrt(disc))
    return -b - root, -b + root, 0.0


def _f64(camera: Camera) -> Camera:
    return Camera(
        *(np.asarray(v, np.float64) for v in (camera.K, camera.dist, camera.R, camera.t)),
        camera.width,
        camera.height,
    )
