"""Sphere projection (eq. 9) and bone lengths."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from hjm_jax.joints import bone_lengths, joint_names
from hjm_jax.kinematics import sphere_project

finite = st.floats(-2000, 2000, allow_nan=False, width=32)


@settings(max_examples=200, deadline=None)
@given(st.tuples(finite, finite, finite), st.tuples(finite, finite, finite), st.floats(50, 500))
def test_sphere_projection_keeps_bone_length(point, centre, radius):
    point, centre = np.array(point, np.float32), np.array(centre, np.float32)
    out = np.asarray(
        sphere_project(jnp.asarray(point), jnp.asarray(centre), jnp.float32(radius)), np.float64
    )
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(np.linalg.norm(out - centre), radius, rtol=1e-4)
    d = point.astype(np.float64) - centre
    if np.linalg.norm(d) > 1e-2:  # direction from the centre is kept (eq. 9 is radial)
        np.testing.assert_allclose((out - centre) / radius, d / np.linalg.norm(d), atol=1e-3)


def test_sphere_projection_against_formula_loop():
    rng = np.random.default_rng(0)
    pts = rng.normal(0, 300, (50, 3))
    centre = np.array([10.0, -20.0, 1400.0])
    out = jax.vmap(sphere_project, in_axes=(0, None, None))(
        jnp.asarray(pts, jnp.float32), jnp.asarray(centre, jnp.float32), jnp.float32(290.0)
    )
    for p, o in zip(pts, np.asarray(out), strict=True):
        ell, m, n = p - centre  # the seed's (l, m, n)
        want = centre + np.array([ell, m, n]) * 290.0 / np.sqrt(ell * ell + m * m + n * n)
        np.testing.assert_allclose(o, want, rtol=1e-5, atol=1e-3)


def test_degenerate_point_is_safe_with_finite_gradient():
    c = jnp.array([1.0, 2.0, 3.0])
    out = sphere_project(c, c, jnp.float32(100.0))
    np.testing.assert_allclose(np.linalg.norm(np.asarray(out - c)), 100.0, rtol=1e-6)
    g = jax.grad(lambda p: jnp.sum(sphere_project(p, c, jnp.float32(100.0))))(c)
    assert np.all(np.isfinite(np.asarray(g)))


def test_bone_lengths_and_names():
    pose = np.array([[0, 0, 0], [0, 0, -290.0], [250.0, 0, -290.0]])
    np.testing.assert_allclose(bone_lengths(pose), [290.0, 250.0])
    assert joint_names("left") == ("left_shoulder", "left_elbow", "left_wrist")
