"""Limb sampling, bilinear sampling, soft vs hard histogram, Bhattacharyya, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SPEC_CAMERA, count_compiles
from hypothesis import example, given, settings
from hypothesis import strategies as st

from hjm_jax.arm import appearance, terms
from hjm_jax.arm.projection import stack
from hjm_jax.data.calibration import camera_from_dict
from hjm_jax.settings import Settings, Term


def _image(seed=0, h=48, w=64):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def test_rectangle_points_geometry_against_loop():
    a, b = jnp.array([10.0, 20.0]), jnp.array([40.0, 60.0])
    xs, ys, w = appearance.rectangle_points(a, b, height=10.0, n_along=5, n_across=4)
    pts = np.stack([np.asarray(xs), np.asarray(ys)], -1)
    d = np.array([30.0, 40.0])
    u = d / 50.0
    n = np.array([-u[1], u[0]])
    want = []
    for i in range(5):
        for j in range(4):
            want.append(
                np.array([10.0, 20.0]) + (i + 0.5) / 5 * d + 10.0 * ((j + 0.5) / 4 - 0.5) * n
            )
    np.testing.assert_allclose(pts, np.array(want), atol=1e-4)
    assert np.all(np.asarray(w) > 0)
    # Kernel falls off across the limb: the centre columns weigh more than the edges.
    wr = np.asarray(w).reshape(5, 4)
    assert wr[0, 1] > wr[0, 0] and wr[0, 2] > wr[0, 3]


def test_pack_matches_host_rgba_view():
    import cv2

    img = _image(9)
    host = cv2.cvtColor(img, cv2.COLOR_RGB2RGBA).view("<u4")[..., 0]
    packed = np.asarray(appearance.pack_rgb(jnp.asarray(img)))
    np.testing.assert_array_equal(packed, host & 0xFFFFFF)
    np.testing.assert_array_equal(np.asarray(appearance.unpack_rgb(jnp.asarray(host))), img)


def test_bilinear_sampling_against_loop_and_nearest():
    img = _image()
    rng = np.random.default_rng(1)
    pts = rng.uniform([-2, -2], [66, 50], (300, 2))
    size = jnp.array([64.0, 48.0])
    packed = appearance.pack_rgb(jnp.asarray(img))
    xs, ys = jnp.asarray(pts[:, 0], jnp.float32), jnp.asarray(pts[:, 1], jnp.float32)
    col, inside = appearance.sample_image(packed, size, xs, ys)
    col, inside = np.asarray(col), np.asarray(inside)
    for (x, y), c, ok in zip(pts, col, inside, strict=True):
        assert ok == (0 <= x <= 63 and 0 <= y <= 47)
        if not ok:
            continue
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        x1, y1 = min(x0 + 1, 63), min(y0 + 1, 47)
        fx, fy = x - x0, y - y0
        want = (
            img[y0, x0] * (1 - fx) * (1 - fy)
            + img[y0, x1] * fx * (1 - fy)
            + img[y1, x0] * (1 - fx) * fy
            + img[y1, x1] * fx * fy
        )
        np.testing.assert_allclose(c, want, atol=2e-3)
    near, _ = appearance.sample_image(
        packed, size, jnp.array([3.2]), jnp.array([4.7]), interpolation="nearest"
    )
    np.testing.assert_array_equal(np.asarray(near)[0], img[5, 3].astype(np.float32))


def test_integer_fast_path_equals_float_path():
    img = appearance.pack_rgb(jnp.asarray(_image(6, 60, 80)))
    rng = np.random.default_rng(8)
    xs = jnp.asarray(rng.uniform(-3, 83, 200), jnp.float32)
    ys = jnp.asarray(rng.uniform(-3, 63, 200), jnp.float32)
    w = jnp.asarray(rng.uniform(0.1, 1, 200), jnp.float32)
    size = jnp.array([80.0, 60.0])
    for bins in (3, 6, 8):
        fast = appearance.region_histogram(img, size, xs, ys, w, bins=bins, interpolation="nearest")
        colours, inside = appearance.sample_image(img, size, xs, ys, interpolation="nearest")
        slow = appearance.hard_histogram(colours, jnp.where(inside, w, 0.0), bins)
        np.testing.assert_allclose(np.asarray(fast), np.asarray(slow), atol=1e-6)


def test_hard_histogram_against_numpy():
    rng = np.random.default_rng(2)
    col = rng.uniform(0, 255.99, (500, 3))
    w = rng.uniform(0.1, 1.0, 500)
    h = np.asarray(
        appearance.hard_histogram(jnp.asarray(col, jnp.float32), jnp.asarray(w, jnp.float32), 8)
    )
    want, _ = np.histogramdd(col, bins=(8, 8, 8), range=[(0, 256)] * 3, weights=w)
    np.testing.assert_allclose(h, want.reshape(-1) / w.sum(), atol=1e-6)


@pytest.mark.parametrize("bins", [4, 8])
def test_soft_histogram_tends_to_hard(bins):
    rng = np.random.default_rng(3)
    width = 256 / bins
    # Keep values away from bin edges, where the limit is 1/2 on each side.
    col = (rng.integers(0, bins, (400, 3)) + rng.uniform(0.1, 0.9, (400, 3))) * width
    w = jnp.asarray(rng.uniform(0.1, 1.0, 400), jnp.float32)
    col = jnp.asarray(col, jnp.float32)
    hard = np.asarray(appearance.hard_histogram(col, w, bins))
    errors = []
    for bw in (0.3, 0.1, 0.02):
        soft = np.asarray(appearance.soft_histogram(col, w, bins, bw))
        np.testing.assert_allclose(soft.sum(), 1.0, atol=1e-5)
        errors.append(np.abs(soft - hard).sum())
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 1e-4


def test_soft_assignment_rows_sum_to_one_and_match_kernel_mass():
    vals = jnp.array([0.0, 17.3, 128.0, 255.0])
    a = np.asarray(appearance.soft_assignment(vals, 8, 0.5))
    np.testing.assert_allclose(a.sum(1), 1.0, atol=1e-6)
    # Independent: kernel mass inside bin 1 ([32, 64)) for value 17.3 with std 16.
    from math import erf, sqrt

    cdf = lambda x: 0.5 * (1 + erf((x - 17.3) / (16.0 * sqrt(2))))  # noqa: E731
    np.testing.assert_allclose(a[1, 1], cdf(64) - cdf(32), atol=1e-5)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 40))
@example(seed=75885, n=3)  # found by this test: soft shares an ulp below zero
def test_histograms_normalised_and_bhattacharyya_bounds(seed, n):
    rng = np.random.default_rng(seed)
    # A fixed shape (40 samples, the first n weighted) so the kernels compile once.
    col = jnp.asarray(rng.uniform(0, 255, (40, 3)), jnp.float32)
    w = jnp.asarray(np.where(np.arange(40) < n, rng.uniform(0.0, 1.0, 40) + 1e-3, 0.0), jnp.float32)
    hard, soft, bc_self, bc_other = _histogram_checks(col, w)
    for h, bc in zip((hard, soft), np.asarray(bc_self), strict=True):
        h = np.asarray(h)
        assert np.all(h >= 0)
        np.testing.assert_allclose(h.sum(), 1.0, atol=1e-5)
        assert abs(bc - 1.0) < 1e-5
    assert 0.0 <= float(bc_other) <= 1.0


@jax.jit
def _histogram_checks(col, w):
    hard = appearance.hard_histogram(col, w, 8)
    soft = appearance.soft_histogram(col, w, 8, 0.5)
    other = appearance.hard_histogram(jnp.flip(col, axis=1) * 0.5, w, 8)
    bc_self = jnp.stack(
        [appearance.bhattacharyya(hard, hard), appearance.bhattacharyya(soft, soft)]
    )
    return hard, soft, bc_self, appearance.bhattacharyya(hard, other)


def test_bhattacharyya_less_than_one_for_different():
    p = jnp.array([0.5, 0.5, 0.0, 0.0])
    q = jnp.array([0.25, 0.25, 0.25, 0.25])
    assert float(appearance.bhattacharyya(p, q)) == pytest.approx(np.sqrt(0.125) * 2, abs=1e-6)
    assert float(appearance.bhattacharyya(p, jnp.array([0.0, 0.0, 0.5, 0.5]))) == 0.0


def test_soft_likelihood_gradient_wrt_3d_joint_is_finite_and_nonzero():
    cam = stack([camera_from_dict(SPEC_CAMERA)])
    # A smooth ramp from red (left) to blue (right) that the limb lies across.
    ramp = np.clip((np.arange(640) - 150) / 300.0, 0, 1)[None, :, None]
    img = (1 - ramp) * np.array([200, 40, 40]) + ramp * np.array([40, 40, 200])
    img = appearance.pack_rgb(jnp.asarray(np.broadcast_to(img, (480, 640, 3)).astype(np.uint8)))
    s = Settings(histogram="soft")
    shoulder = jnp.array([-200.0, 0.0, 1450.0])
    wrist = jnp.array([40.0, 0.0, 1450.0])
    ref = appearance.soft_histogram(jnp.array([[200.0, 40.0, 40.0]]), jnp.ones(1), 8, 0.5)
    limb = Term("limb", "limb", (0, 1), factors=(1,))
    table = terms.Table((limb,), (limb,), (0,))

    def f(p):
        pose = jnp.stack([shoulder, p, p])
        scoring = terms.Scoring(s.regions, s.histogram, s.likelihood, table)
        evidence = terms.Evidence(img[None], cam, ref[None, None], jnp.zeros((1, 1, 1, 4)), None)
        return terms.term_scores(scoring, (0,), evidence, pose, jnp.ones(1), kind="soft")[0]

    g = np.asarray(jax.jit(jax.grad(f))(wrist))
    assert np.all(np.isfinite(g)) and np.abs(g).max() > 0
    # Pulling the wrist back onto the red side raises the similarity: the gradient says so.
    assert g[0] < 0


def test_vmapped_region_histogram_matches_loop_and_does_not_recompile():
    img = appearance.pack_rgb(jnp.asarray(_image(4, 120, 160)))
    size = jnp.array([160.0, 120.0])
    rng = np.random.default_rng(5)
    starts = jnp.asarray(rng.uniform(10, 100, (16, 2)), jnp.float32)
    ends = jnp.asarray(rng.uniform(10, 100, (16, 2)), jnp.float32)

    def one(a, b):
        xs, ys, w = appearance.rectangle_points(a, b, height=10.0, n_along=12, n_across=4)
        return appearance.region_histogram(img, size, xs, ys, w, bins=8)

    batched = jax.jit(jax.vmap(one))
    out = np.asarray(batched(starts, ends))
    for i in range(16):
        np.testing.assert_allclose(out[i], np.asarray(one(starts[i], ends[i])), atol=1e-6)
    shifted = starts + 1.0
    with count_compiles() as n:
        batched(shifted, ends).block_until_ready()
    assert n[0] == 0


@pytest.mark.parametrize(
    "kind, interpolation", [("hard", "nearest"), ("hard", "bilinear"), ("soft", "bilinear")]
)
def test_batched_region_histograms_match_region_by_region(kind, interpolation):
    """Many regions over views of different sizes in one call equal `region_histogram` run
    region by region on each region's own view (the loop is the reference)."""
    rng = np.random.default_rng(11)
    frames = jnp.stack([appearance.pack_rgb(jnp.asarray(_image(s, 90, 120))) for s in (1, 2)])
    sizes = jnp.array([[120.0, 90.0], [100.0, 70.0]])  # view 1 is padded to 120 x 90
    views = jnp.array([0, 1, 1, 0, 1], jnp.int32)
    xs = jnp.asarray(rng.uniform(-10, 130, (5, 40)), jnp.float32)
    ys = jnp.asarray(rng.uniform(-10, 100, (5, 40)), jnp.float32)
    ws = jnp.asarray(rng.uniform(0, 1, (5, 40)), jnp.float32)
    opts = dict(bins=6, kind=kind, bandwidth=0.5, interpolation=interpolation)
    out = np.asarray(appearance.region_histograms(frames, sizes, views, xs, ys, ws, **opts))
    for r in range(5):
        v = int(views[r])
        want = appearance.region_histogram(frames[v], sizes[v], xs[r], ys[r], ws[r], **opts)
        np.testing.assert_allclose(out[r], np.asarray(want), atol=1e-6)


def test_an_empty_region_has_an_empty_histogram_not_nan():
    """Every sample outside the image (weights 0): the histogram is all zeros, hard and soft,
    and its similarity to anything is 0 (mutation check: the normaliser's guard)."""
    colours = jnp.full((12, 3), 100.0, jnp.float32)
    weights = jnp.zeros(12, jnp.float32)
    for hist in (
        appearance.hard_histogram(colours, weights, 8),
        appearance.soft_histogram(colours, weights, 8, 0.5),
    ):
        np.testing.assert_array_equal(np.asarray(hist), 0.0)
        full = appearance.hard_histogram(colours, jnp.ones(12, jnp.float32), 8)
        assert float(appearance.bhattacharyya(hist, full)) == 0.0
