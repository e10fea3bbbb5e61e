"""The likelihood's additions against independent references: region geometry by brute force,
the joint-limit prior against NumPy, the spatial template against a loop, the width
measurement on an image of known width, the dominant-mode estimate against a NumPy mean
shift, the adaptive tempering exponent against a grid search, and the image-driven
proposal's rays and densities (rays against cv2.projectPoints, densities integrated by
Monte Carlo over the sphere)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import flexion_past_range

import hjm_jax as hjm
from hjm_jax.arm import appearance, regions, seeding, terms
from hjm_jax.arm.projection import stack
from hjm_jax.data.calibration import camera_from_dict, project_points, rodrigues
from hjm_jax.data.opencv import cv2
from hjm_jax.filters.base import effective_sample_size, tempering_exponent, weighted_mode

S = hjm.Settings()
UV = jnp.array([[100.0, 120.0], [160.0, 200.0]])  # parent, child projections
WIDTH = 14.0


def _frame(a, along, across):
    """Sample points in the limb's frame: along from the parent (px), across (px)."""
    d = np.asarray(UV[1] - UV[0])
    length = np.linalg.norm(d)
    u = d / length
    n = np.array([-u[1], u[0]])
    rel = np.stack([np.asarray(a[0]), np.asarray(a[1])], -1) - np.asarray(UV[0])
    return rel @ u, rel @ n, length


def test_disc_samples_are_the_grid_points_within_the_radius():
    xs, ys, w = regions.disc_region(S.regions, UV[1:], WIDTH)
    r = S.regions.disc_scale * WIDTH
    side = 2 * r
    g = (np.arange(S.regions.patch_samples) + 0.5) / S.regions.patch_samples - 0.5
    gx, gy = np.meshgrid(g * side, g * side)
    inside = gx**2 + gy**2 <= r * r  # brute force over the grid
    assert int(np.sum(np.asarray(w) > 0)) == int(inside.sum())
    d = np.hypot(np.asarray(xs) - float(UV[1, 0]), np.asarray(ys) - float(UV[1, 1]))
    assert np.all(d[np.asarray(w) > 0] <= r + 1e-4)


def test_beyond_lies_past_the_child():
    xs, ys, w = regions.beyond_region(S.regions, UV, WIDTH)
    along, across, length = _frame((xs, ys), None, None)
    lo, hi = length + 0.5 * WIDTH, length + (0.5 + S.regions.beyond) * WIDTH
    assert np.all((along > lo - 1e-3) & (along < hi + 1e-3))
    assert np.all(np.abs(across) <= 0.5 * S.regions.limb_fill * WIDTH + 1e-3)


def test_flexion_prior_matches_numpy():
    rng = np.random.default_rng(0)
    poses = rng.normal(0, 200, (64, 3, 3))
    got = np.asarray(jax.vmap(lambda p: terms.flexion_prior(S.likelihood, p))(jnp.asarray(poses)))
    for p, g in zip(poses, got, strict=True):
        assert g == pytest.approx(flexion_past_range(p, S.likelihood.max_flexion), abs=2e-3)
    assert np.any(got > 0) and np.any(got == 0)


def test_template_similarity_matches_a_loop():
    rng = np.random.default_rng(1)
    c = rng.uniform(0, 255, (5, 64, 3))
    ref = np.concatenate([rng.uniform(0, 255, (5, 64, 3)), rng.integers(0, 2, (5, 64, 1))], -1)
    inside = rng.integers(0, 2, (5, 64)).astype(np.float32)
    w = rng.uniform(0.1, 1, 64)
    got = np.asarray(terms.template_similarity(S.likelihood.template_std, c, inside, ref, w))
    for r in range(5):
        num = den = 0.0
        for s in range(64):
            k = w[s] * inside[r, s] * ref[r, s, 3]
            num += k * np.exp(
                -0.5 * np.sum((c[r, s] - ref[r, s, :3]) ** 2) / S.likelihood.template_std**2
            )
            den += k
        assert got[r] == pytest.approx(num / den if den else 0.0, rel=1e-4, abs=1e-6)
    same = terms.template_similarity(
        S.likelihood.template_std, ref[..., :3], np.ones((5, 64)), ref, w
    )
    assert np.allclose(np.where(ref[..., 3].sum(-1) > 0, 1.0, 0.0), same, atol=1e-5)


def _bar_camera():
    return camera_from_dict(
        {
            "width": 320,
            "height": 240,
            "K": [[500.0, 0, 160.0], [0, 500.0, 120.0], [0, 0, 1]],
            "R": [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]],
            "t": [0.0, 0.0, 0.0],
        }
    )


@pytest.mark.parametrize("bar_px", [10, 16, 24])
def test_measured_width_is_the_drawn_width(bar_px):
    """A horizontal bar of known width (px) on a background of another colour: the width read
    off frame 0 is the bar's, within the strips' 2 px spacing."""
    cam = _bar_camera()
    img = np.full((240, 320, 3), (40, 90, 160), np.uint8)
    img[120 - bar_px // 2 : 120 + bar_px // 2, :] = (200, 180, 60)
    z = 3000.0
    pose = np.array([[-300.0, 0.0, z], [0.0, 0.0, z], [250.0, 0.0, z]])
    # Bones chosen so the anthropometric prior (a third of the bone, at this depth) does not
    # clip the measurement: prior = bone / 3 * f / z px.
    bones = jnp.full(2, 3.0 * bar_px * z / 500.0)
    frames = appearance.pack_rgb(jnp.asarray(img))[None]
    widths = regions.measure_widths(
        S.regions, S.histogram, frames, stack([cam]), jnp.asarray(pose), bones
    )
    assert np.all(np.abs(np.asarray(widths) - bar_px) <= 2.0)


def test_weighted_mode_is_a_numpy_mean_shift_and_stays_on_one_branch():
    rng = np.random.default_rng(2)
    near = rng.normal([0, 0, 0], 8, (120, 3))
    far = rng.normal([0, 0, 200], 8, (80, 3))
    x = np.concatenate([near, far]).astype(np.float32)
    logw = np.log(np.full(200, 1 / 200, np.float32))
    logw[5] += 1.0  # the heaviest particle, on the near branch
    logw -= np.log(np.exp(logw).sum())
    got = np.asarray(weighted_mode(jnp.asarray(logw), jnp.asarray(x), 30.0, 4))
    m = x[np.argmax(logw)].astype(np.float64)
    for _ in range(4):  # the reference: a plain loop of weighted mean shift
        k = np.exp(logw) * np.exp(-0.5 * np.sum((x - m) ** 2, -1) / 30.0**2)
        m = (k[:, None] * x).sum(0) / k.sum()
    assert np.allclose(got, m, atol=1e-3)
    assert np.linalg.norm(got - near.mean(0)) < 5.0
    mean = (np.exp(logw)[:, None] * x).sum(0)
    assert mean[2] > 60.0  # the weighted mean lies between the branches


@pytest.mark.parametrize("target", [0.3, 0.5, 0.8])
def test_tempering_exponent_is_the_largest_keeping_the_ess(target):
    rng = np.random.default_rng(3)
    ll = jnp.asarray(rng.normal(0, 30, 400), jnp.float32)
    beta = float(tempering_exponent(ll, target))
    centred = np.asarray(ll, np.float64) - float(ll.max())

    def ess(b):
        """The effective sample size's share, (sum w)^2 / (N sum w^2), at each exponent in
        `b` (float64 NumPy, independent of the package)."""
        lw = np.multiply.outer(np.atleast_1d(b), centred)
        w = np.exp(lw - lw.max(-1, keepdims=True))
        return w.sum(-1) ** 2 / (w * w).sum(-1) / centred.size

    grid = np.linspace(0, 1, 4001)[1:]
    best = grid[ess(grid) >= target].max()  # brute force over the grid
    assert ess(beta)[0] >= target - 1e-4
    assert beta == pytest.approx(best, abs=2e-3)
    lw = beta * jnp.asarray(centred, jnp.float32)
    share = float(effective_sample_size(lw - jax.scipy.special.logsumexp(lw))) / centred.size
    assert share == pytest.approx(ess(beta)[0], rel=1e-4)
    assert float(tempering_exponent(ll * 1e-6, target)) == 1.0  # a flat likelihood: no softening


def _camera():
    return camera_from_dict(
        {
            "width": 640,
            "height": 480,
            "K": [[800.0, 0.7, 330.0], [0, 795.0, 236.0], [0, 0, 1]],
            "dist": [-0.12, 0.03, 4e-4, -3e-4, 0.0],
            "rvec": [0.1, -0.2, 0.05],
            "t": [50.0, -30.0, 4000.0],
        }
    )


def test_pixel_rays_pass_through_the_points_that_project_there():
    cam = _camera()
    rng = np.random.default_rng(4)
    pts = rng.uniform([-600, -400, -300], [600, 400, 300], (50, 3))
    uv, _ = project_points(cam, pts)
    dev = stack([cam])
    one = jax.tree.map(lambda a: a[0], dev)
    for p, q in zip(pts, uv, strict=True):
        o, d = seeding.pixel_ray(one, jnp.asarray(q, jnp.float32))
        o, d = np.asarray(o, np.float64), np.asarray(d, np.float64)
        off = p - o
        assert np.linalg.norm(off - (off @ d) * d) < 0.5  # mm from the ray
    # cv2's own undistortion agrees on the normalised coordinates of one pixel.
    K = np.asarray(cam.K)
    K0 = K.copy()
    K0[0, 1] = 0.0
    q = np.array([[[400.0, 300.0]]])
    und = cv2.undistortPoints(q, K0, np.asarray(cam.dist)).reshape(2)
    o, d = seeding.pixel_ray(
        one._replace(K=one.K.at[0, 1].set(0.0)), jnp.asarray(q.reshape(2), jnp.float32)
    )
    d_cam = np.asarray(cam.R) @ np.asarray(d)
    assert np.allclose(d_cam[:2] / d_cam[2], und, atol=1e-4)


def test_ray_sphere_meets_where_numpy_says():
    o, d = jnp.zeros(3), jnp.array([0.0, 0.0, 1.0])
    near, far, hit = seeding.ray_sphere(o, d, jnp.array([30.0, 0.0, 1000.0]), 50.0)
    assert bool(hit)
    assert float(near) == pytest.approx(1000 - 40, abs=1e-3)
    assert float(far) == pytest.approx(1000 + 40, abs=1e-3)
    assert not bool(seeding.ray_sphere(o, d, jnp.array([80.0, 0.0, 1000.0]), 50.0)[2])


def _uniform_on_sphere(rng, centre, radius, n):
    v = rng.normal(size=(n, 3))
    return centre + radius * v / np.linalg.norm(v, axis=1, keepdims=True)


def test_proposal_densities_integrate_to_one_over_the_sphere():
    """Both densities are per mm^2 of the sphere: their Monte Carlo integrals over it (4 pi r^2
    times the mean at uniform points) are 1 within 10% (the image draw loses a little where a
    cell's pixels miss the sphere near its silhouette; distortion's area change is left out).
    With 400 000 points the Monte Carlo error is under 2%."""
    cam = _camera()
    one = jax.tree.map(lambda a: a[0], stack([cam]))
    rng = np.random.default_rng(5)
    centre = jnp.array([100.0, -50.0, 200.0])
    radius = jnp.float32(250.0)
    img = rng.integers(0, 255, (480, 640, 3)).astype(np.uint8)
    frame = appearance.pack_rgb(jnp.asarray(img))
    reference = jnp.asarray(rng.dirichlet(np.ones(512)), jnp.float32)
    window = jax.jit(seeding.window, static_argnums=(0, 1))
    win = window(S.proposal, S.histogram.bins, one, frame, reference, centre, radius)
    u = jnp.asarray(_uniform_on_sphere(rng, np.asarray(centre), 250.0, 400_000), jnp.float32)
    area = 4 * np.pi * 250.0**2
    g = np.exp(np.asarray(jax.jit(seeding.log_density)(one, win, centre, u), np.float64))
    assert area * g.mean() == pytest.approx(1.0, abs=0.1)
    means = jnp.asarray(_uniform_on_sphere(rng, np.asarray(centre), 250.0, 16), jnp.float32)
    dynamics_density = jax.jit(seeding.log_dynamics_density)
    # Isotropic (eq. 8's noise) and stretched along a direction (the motion-shaped proposal).
    stretched = np.linalg.cholesky(
        40.0 * np.eye(3) + 300.0 * np.outer([0.6, 0.0, 0.8], [0.6, 0, 0.8])
    )
    for tril in (np.sqrt(40.0) * np.eye(3), stretched):
        p = np.exp(np.asarray(dynamics_density(u, means, centre, radius, jnp.asarray(tril))))
        assert area * p.mean() == pytest.approx(1.0, abs=0.05)
    # Drawn points lie on the sphere and inside the window's cells of positive probability.
    x = seeding.draw(jax.random.PRNGKey(0), one, win, centre, radius, 500)
    assert np.allclose(np.linalg.norm(np.asarray(x - centre), axis=1), 250.0, atol=0.05)
    assert np.all(np.isfinite(np.asarray(seeding.log_density(one, win, centre, x))))


def test_edge_score_is_the_contrast_across_the_sides_and_peaks_on_the_outline():
    """A vertical bar 16 px wide: the edge score of a limb along the bar's axis with the
    bar's width is the contrast of the two colours (a loop over the sample pairs gives the
    same), and a limb shifted off the outline scores less."""
    cam = _bar_camera()
    img = np.full((240, 320, 3), (40, 90, 160), np.uint8)
    img[:, 152:168] = (200, 180, 60)
    frames = appearance.pack_rgb(jnp.asarray(img))[None]
    cams = stack([cam])
    term = hjm.Term("e", "edges", (0, 1), factors=(1,))
    z = 3000.0

    def score(x_px):
        x = (x_px - 160.0) * z / 500.0
        pose = jnp.asarray([[x, -600.0, z], [x, 600.0, z], [x, 900.0, z]], jnp.float32)
        geometry = regions.Geometry(jnp.full((1, 2), 16.0), regions.depths(cams, pose))
        return float(terms.edge_scores(S.regions, frames, cams, (term,), pose, geometry)[0, 0])

    contrast = np.linalg.norm(np.array([200, 180, 60]) - np.array([40, 90, 160])) / (255 * 3**0.5)
    inner, outer = regions.edge_points(S.regions, jnp.array([[160.0, 20.0], [160.0, 220.0]]), 16.0)
    pairs = [
        np.linalg.norm(
            img[int(round(i[1])), int(round(i[0]))].astype(float)
            - img[int(round(o[1])), int(round(o[0]))].astype(float)
        )
        / (255 * 3**0.5)
        for i, o in zip(np.asarray(inner), np.asarray(outer), strict=True)
    ]
    assert np.mean(pairs) == pytest.approx(contrast, abs=1e-6)
    assert score(160.0) == pytest.approx(contrast, abs=0.02)
    assert score(166.0) < 0.7 * score(160.0)


def test_region_widths_follow_depth_with_several_views_and_not_with_one():
    """A limb carried 1 m towards the cameras (a body walking towards them) looks wider: the
    regions' widths are each view's frame-0 width times z0 / z (z the mean depth of the
    region's joints in that view, computed here in NumPy) with several views at the
    defaults, never with one view (its depth is its weakest guess); the seed's filter keeps
    frame 0's. Three distinct cameras (other distances, one turned), each its own widths."""
    base = _bar_camera()
    turn = rodrigues(np.array([0.0, 0.4, 0.0]))
    cams = [
        base,
        base._replace(t=np.array([50.0, -20.0, 600.0])),
        base._replace(R=turn, t=np.array([-900.0, 0.0, 400.0])),
    ]
    pose0 = np.array([[0.0, -300.0, 3000.0], [0.0, 0.0, 3100.0], [0.0, 300.0, 3200.0]])
    pose = pose0 - [0.0, 0.0, 1000.0]
    terms = (
        S.likelihood.terms[0],
        hjm.settings.TERMS["hand_disc"],
    )  # upper arm (joints 0, 1); wrist
    w0 = np.array([[16.0, 11.0], [12.0, 8.0], [20.0, 14.0]])

    def widths(settings, views):
        stacked = stack(cams[:views])
        depths0 = regions.depths(stacked, jnp.asarray(pose0, jnp.float32))
        geometry = regions.Geometry(jnp.asarray(w0[:views], jnp.float32), depths0)
        out = regions.region_widths(
            settings.regions, terms, stacked, jnp.asarray(pose, jnp.float32), geometry
        )
        return np.asarray(out)

    followed = []
    for v, cam in enumerate(cams):
        z0 = pose0 @ np.asarray(cam.R).T[:, 2] + np.asarray(cam.t)[2]
        z = pose @ np.asarray(cam.R).T[:, 2] + np.asarray(cam.t)[2]
        followed.append([w0[v, 0] * z0[:2].mean() / z[:2].mean(), w0[v, 1] * z0[2] / z[2]])
    followed = np.asarray(followed)
    assert len({round(r, 3) for r in (followed / w0).ravel()}) == 6  # six different ratios
    np.testing.assert_allclose(widths(S, 3), followed, rtol=1e-5)
    np.testing.assert_allclose(widths(S, 1), w0[:1], rtol=1e-6)
    np.testing.assert_allclose(widths(hjm.Settings.paper(), 3), w0, rtol=1e-6)
    no_views = S.replace(width_with_depth_views=False)
    np.testing.assert_allclose(widths(no_views, 3), w0, rtol=1e-6)
