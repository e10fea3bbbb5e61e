"""Sphere projection (eq. 9) and bone lengths."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from hjm_jax.arm.kinematics import sphere_project
from hjm_jax.joints import chain, joint_names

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


def test_chain_of_each_root_and_names():
    assert joint_names("left") == ("left_shoulder", "left_elbow", "left_wrist")
    tracked, fixed = chain("tracked"), chain("fixed")
    assert (tracked.tracked, tracked.parents, tracked.root) == ((0, 1, 2), (-1, 0, 1), "tracked")
    assert (fixed.tracked, fixed.parents, fixed.root) == ((1, 2), (-1, 0), "fixed")
    assert fixed.names("left") == ["left_elbow", "left_wrist"]
    init = np.arange(9.0).reshape(3, 3)
    moved = np.full((4, 2, 3), -1.0)
    full = fixed.full_pose(moved, init)
    assert full.shape == (4, 3, 3)
    np.testing.assert_array_equal(full[:, 0], np.broadcast_to(init[0], (4, 3)))
    np.testing.assert_array_equal(full[:, 1:], moved)


def test_a_point_at_the_centre_goes_down_the_fallback_axis():
    """The documented fallback: centre + radius * (0, 0, -1), exactly (mutation check)."""
    c = jnp.array([1.0, 2.0, 3.0])
    out = sphere_project(c, c, jnp.float32(100.0))
    np.testing.assert_allclose(np.asarray(out), [1.0, 2.0, -97.0], atol=1e-5)
