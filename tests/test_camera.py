"""Projection against cv2.projectPoints, skew against an independent formula, edge cases."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SPEC_CAMERA, count_compiles, random_camera
from hypothesis import given, settings
from hypothesis import strategies as st

from hjm_jax.arm.projection import project, to_device
from hjm_jax.data.calibration import camera_from_dict, project_points


def _points(rng, n=200):
    return rng.normal([0, 0, 1300], [400, 300, 400], (n, 3))


def _cv2_pixels(cam, pts):
    rvec, _ = cv2.Rodrigues(np.asarray(cam.R))
    K = np.asarray(cam.K).copy()
    K[0, 1] = 0.0
    px, _ = cv2.projectPoints(pts, rvec, np.asarray(cam.t), K, np.asarray(cam.dist))
    return px.reshape(-1, 2)


@pytest.mark.parametrize("seed", range(5))
def test_matches_cv2_project_points(seed):
    rng = np.random.default_rng(seed)
    cam = random_camera(rng)
    pts = _points(rng)
    ours = np.asarray(
        jax.vmap(project, in_axes=(None, 0))(to_device(cam), jnp.asarray(pts, jnp.float32))[0]
    )
    np.testing.assert_allclose(ours, _cv2_pixels(cam, pts), atol=1e-3 * 10, rtol=0)
    # float64 NumPy path of the same formula: 1e-3 px.
    np.testing.assert_allclose(
        project_points(cam, pts)[0], _cv2_pixels(cam, pts), atol=1e-3, rtol=0
    )


def test_float32_within_1e3_px_of_cv2_in_view():
    rng = np.random.default_rng(7)
    cam = random_camera(rng, distortion=True)
    pts = rng.normal([0, 0, 1300], [150, 100, 150], (500, 3))
    ours = np.asarray(
        jax.vmap(project, in_axes=(None, 0))(to_device(cam), jnp.asarray(pts, jnp.float32))[0]
    )
    # The float32 input itself rounds points by ~1e-4 mm; compare on the same rounded points.
    ref = _cv2_pixels(cam, pts.astype(np.float32).astype(np.float64))
    np.testing.assert_allclose(ours, ref, atol=1e-3, rtol=0)


@pytest.mark.parametrize("skew", [-3.0, 0.7, 12.0])
def test_skew_independent_formula(skew):
    rng = np.random.default_rng(3)
    cam = random_camera(rng, skew=skew)
    pts = _points(rng)
    px = np.asarray(project_points(cam, pts)[0])
    # Independent: cv2 without skew, then shift u by skew * y_d, y_d recovered from v.
    base = _cv2_pixels(cam, pts)
    K = np.asarray(cam.K)
    yd = (base[:, 1] - K[1, 2]) / K[1, 1]
    want = base + np.stack([skew * yd, np.zeros_like(yd)], -1)
    np.testing.assert_allclose(px, want, atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(
    st.integers(0, 2**31 - 1),
    st.floats(-5.0, 5.0),
    st.lists(st.floats(-200, 200), min_size=3, max_size=3),
)
def test_projection_property_against_independent_formula(seed, skew, offset):
    rng = np.random.default_rng(seed)
    cam = random_camera(rng, skew=skew)
    pts = np.array([[0.0, 0.0, 1300.0]]) + np.array(offset)
    px, ok = project_points(cam, pts)
    assert np.all(np.isfinite(px)) and bool(ok[0])
    base = _cv2_pixels(cam, pts)
    K = np.asarray(cam.K)
    yd = (base[:, 1] - K[1, 2]) / K[1, 1]
    np.testing.assert_allclose(px, base + np.stack([skew * yd, 0 * yd], -1), atol=1e-6)


def test_spec_example_pixel():
    cam = camera_from_dict(SPEC_CAMERA)
    px, ok = project_points(cam, np.array([-200.0, 0.0, 1450.0]))
    assert ok
    np.testing.assert_allclose(px, [262.857, 197.143], atol=1e-3)


def test_behind_camera_is_finite_and_flagged():
    cam = to_device(camera_from_dict(SPEC_CAMERA))
    pts = jnp.array(
        [[0.0, -3500.0, 1300.0], [0.0, -5000.0, 1300.0], [1e5, -3499.0, 0.0], [0.0, 0.0, 1300.0]]
    )
    px, ok = jax.vmap(project, in_axes=(None, 0))(cam, pts)
    assert np.all(np.isfinite(np.asarray(px)))
    assert list(np.asarray(ok)) == [False, False, False, True]
    grad = jax.grad(lambda p: jnp.sum(project(cam, p)[0]))(pts[0])
    assert np.all(np.isfinite(np.asarray(grad)))


def test_jit_vmap_and_no_recompile():
    rng = np.random.default_rng(1)
    cams = [to_device(random_camera(rng)) for _ in range(2)]
    pts = jnp.asarray(_points(rng, 64), jnp.float32)
    fn = jax.jit(jax.vmap(project, in_axes=(None, 0)))
    eager = jax.vmap(project, in_axes=(None, 0))(cams[0], pts)[0]
    np.testing.assert_allclose(np.asarray(fn(cams[0], pts)[0]), np.asarray(eager), atol=1e-3)
    moved = pts + 1.0
    with count_compiles() as n:
        fn(cams[1], moved)[0].block_until_ready()
    assert n[0] == 0


def test_points_beyond_the_distortion_models_range_are_evaluated_at_its_edge():
    """Far off axis (normalised radius over 3, where the polynomial means nothing) a point is
    flagged not visible and lands where the point at radius 3 in the same direction does."""
    cam = camera_from_dict({**SPEC_CAMERA, "dist": [-0.2, 0.05, 0.001, -0.001, 0.01]})
    R, t = np.asarray(cam.R), np.asarray(cam.t)
    centre = -R.T @ t
    uv = []
    for radius in (3.0, 5.0, 40.0):  # normalised radius of the point, along one direction
        direction_cam = np.array([0.6 * radius, -0.8 * radius, 1.0])
        point = centre + R.T @ (direction_cam * 2000.0)
        px, visible = project_points(cam, point[None])
        uv.append(px[0])
        assert bool(visible[0]) == (radius <= 3.0)
    np.testing.assert_allclose(uv[1], uv[0], atol=1e-6)
    np.testing.assert_allclose(uv[2], uv[0], atol=1e-6)
