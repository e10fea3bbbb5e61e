"""Views weighted by what they see, gradients of every joint's factor, refinement through the
soft histogram, and the options off by default: each against an independent reference (a
one-view scene, finite differences, the truth) or a property it must have."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SPEC_CAMERA, count_compiles, hard_histogram_loop, rendered_views

import hjm_jax as hjm
from hjm_jax.arm import appearance, regions, terms, views
from hjm_jax.arm.model import ArmModel
from hjm_jax.arm.projection import stack
from hjm_jax.arm.scene import make_scene
from hjm_jax.data.calibration import camera_from_dict
from hjm_jax.filters.base import JointContext
from hjm_jax.joints import chain
from hjm_jax.settings import SEED_TERMS, Appearance, Settings

SHOULDER = np.array([-200.0, 0.0, 1450.0])


@pytest.fixture(scope="module")
def three_views():
    videos, cams, truth = rendered_views(2, seed=3, views=3)
    frames = jnp.stack([appearance.pack_rgb(jnp.asarray(v[0])) for v in videos])
    return frames, cams, truth


@functools.partial(jax.jit, static_argnums=(0, 1))
def _scene(settings, ch, frames, cams, pose, weights):
    return make_scene(settings, ch, frames, cams, pose, weights, settings.traced())


def _model(settings, frames, cams, pose, weights=None):
    ch = chain("tracked")
    weights = jnp.ones(len(cams)) if weights is None else jnp.asarray(weights, jnp.float32)
    scene = _scene(settings, ch, frames, stack(cams), jnp.asarray(pose, jnp.float32), weights)
    return ArmModel(scene, settings, ch)


def test_view_scores_are_each_views_own_scores_weighted(three_views):
    """The per-view scores of three views equal the scores of three one-view scenes; the
    weighted reduction equals the weighted sum (a prior counted once). Regions keep frame
    0's widths in both, and every term in both tables (`max_views` lifted), so the scenes
    differ only in their views."""
    frames, cams, truth = three_views
    every_term = tuple(t._replace(max_views=0) for t in Settings().likelihood.terms)
    s = Settings(width_with_depth_views=False, terms=every_term)
    pose = jnp.asarray(truth[1] + np.array([[0, 0, 0], [15, -5, 10], [-20, 10, 5]]), jnp.float32)
    weights = np.array([0.5, 1.0, 2.0])
    model = _model(s, frames, cams, truth[0], weights)
    which = tuple(range(len(model.table.terms)))
    dyn = model.init_state(jnp.asarray(truth[0], jnp.float32))
    per_view = np.asarray(jax.jit(lambda p: model._view_scores(which, p, frames, dyn))(pose))
    for v in range(3):
        one = _model(s, frames[v : v + 1], cams[v : v + 1], truth[0])
        one_dyn = one.init_state(jnp.asarray(truth[0], jnp.float32))
        obs = frames[v : v + 1]
        got = np.asarray(
            jax.jit(lambda p, one=one, d=one_dyn, obs=obs: one._scores(which, p, obs, d))(pose)
        )
        # Each view's penalty gates are its own; a one-view scene's scores carry them.
        gates = np.asarray(one.scene.gates[0])
        np.testing.assert_allclose(np.asarray(model.scene.gates[v]), gates, atol=1e-6)
        prior = np.array([t.region == "flexion" for t in model.table.terms])
        np.testing.assert_allclose(np.where(prior, 1.0, gates) * per_view[:, v], got, atol=1e-5)
    table_terms = model.table.terms
    reduced = np.asarray(terms.reduce_views(table_terms, jnp.asarray(per_view), weights))
    for i, t in enumerate(table_terms):
        want = per_view[i, 0] if t.region == "flexion" else per_view[i] @ weights
        assert reduced[i] == pytest.approx(want, abs=1e-5)


def _rgb(packed):
    """(H, W, 3) float64 channels of a packed (H, W) uint32 frame."""
    words = np.asarray(packed).astype(np.int64)
    return np.stack([(words >> shift) & 255 for shift in (0, 8, 16)], -1).astype(np.float64)


def _inside(rgb, x, y):
    h, w = rgb.shape[:2]
    return 0 <= x <= w - 1 and 0 <= y <= h - 1


def _nearest(rgb, x, y):
    h, w = rgb.shape[:2]
    return rgb[int(np.round(np.clip(y, 0, h - 1))), int(np.round(np.clip(x, 0, w - 1)))]


def _bilinear(rgb, x, y):
    h, w = rgb.shape[:2]
    x, y = np.clip(x, 0, w - 1), np.clip(y, 0, h - 1)
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    top = rgb[y0, x0] * (1 - fx) + rgb[y0, x1] * fx
    bottom = rgb[y1, x0] * (1 - fx) + rgb[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def _by_hand(settings, term, ref, rgb, cam, pose, pose0, widths):
    """One term's score in one view at `pose`, outside the model's scoring: the package's
    region geometry (its samplers, checked in test_regions) at the NumPy projection, the
    pixels read, histogrammed and compared in float64 loops; the flexion prior in NumPy."""
    from hjm_jax.data.calibration import project_points

    r = settings.regions
    if term.region == "flexion":
        upper, fore = pose[1] - pose[0], pose[2] - pose[1]
        cos = upper @ fore / np.sqrt((upper @ upper) * (fore @ fore))
        flexion = np.arccos(np.clip(cos, -1 + 1e-6, 1 - 1e-6))
        return max(flexion - np.deg2rad(settings.likelihood.max_flexion), 0.0)

    def points(t, at, density=1):
        uv, visible = project_points(cam, at)
        assert visible.all()
        uv = jnp.asarray(uv[np.asarray(t.joints)], jnp.float32)
        width = widths[regions.limb_of(t)]
        if t.region == "edges":
            return [np.asarray(a, np.float64) for a in regions.edge_points(r, uv, width)]
        sampled = regions.SAMPLERS[t.region](r, uv, width, density)
        return [np.asarray(a, np.float64) for a in sampled]

    if term.region == "edges":
        inner, outer = points(term, pose)
        diffs = [
            np.linalg.norm(_nearest(rgb, *a) - _nearest(rgb, *b)) / (255 * np.sqrt(3))
            for a, b in zip(inner, outer, strict=True)
            if _inside(rgb, *a) and _inside(rgb, *b)
        ]
        return np.mean(diffs) if diffs else 0.0
    if term.region == "template":
        xs, ys, kernel = points(term, pose)
        xs0, ys0, _ = points(ref, pose0)
        total = match = 0.0
        for x, y, x0, y0, k in zip(xs, ys, xs0, ys0, kernel, strict=True):
            if _inside(rgb, x, y) and _inside(rgb, x0, y0):
                d2 = np.sum((_bilinear(rgb, x, y) - _bilinear(rgb, x0, y0)) ** 2)
                match += k * np.exp(-0.5 * d2 / settings.likelihood.template_std**2)
                total += k
        return match / total if total > 0 else 0.0
    bins = settings.histogram.bins
    now = hard_histogram_loop(rgb, *points(term, pose), bins)
    # The references are sampled REFERENCE_DENSITY times more densely (along and across).
    then = hard_histogram_loop(rgb, *points(ref, pose0, regions.REFERENCE_DENSITY), bins)
    return np.sum(np.sqrt(now * then))


def test_view_scores_against_each_views_terms_by_hand(three_views):
    """Every term's score in each of three views (distinct cameras and images, references
    from each view's frame 0) against the term scored by hand in that view alone: the
    view's own projection, pixels, histogram loop and float64 Bhattacharyya; the template's
    bilinear colours and match; the edges' contrast; the flexion prior. Nothing of the
    model's scoring path is shared but the region geometry."""
    frames, cams, truth = three_views
    every_term = tuple(t._replace(max_views=0) for t in Settings().likelihood.terms)
    s = Settings(width_with_depth_views=False, terms=every_term).validate()
    rng = np.random.default_rng(7)
    pose = truth[0] + rng.normal(0, 12, (3, 3))
    model = _model(s, frames, cams, truth[0])
    which = tuple(range(len(model.table.terms)))
    assert {t.region for t in model.table.terms} == {
        "limb",
        "disc",
        "beyond",
        "template",
        "edges",
        "flexion",
    }
    dyn = model.init_state(jnp.asarray(truth[0], jnp.float32))
    got = np.asarray(
        jax.jit(lambda p: model._view_scores(which, p, frames, dyn))(jnp.asarray(pose, jnp.float32))
    )
    widths = np.asarray(model.scene.geometry.widths)
    assert np.ptp(widths[:, 0]) > 0.5  # the views see the arm at different sizes
    by_name = {t.name: t for t in s.likelihood.terms}
    for v, cam in enumerate(cams):
        rgb = _rgb(frames[v])
        for i, t in enumerate(model.table.terms):
            ref = by_name[t.reference] if t.reference else t
            want = _by_hand(s, t, ref, rgb, cam, pose, truth[0], widths[v])
            assert got[i, v] == pytest.approx(want, abs=2e-4), (t.name, v)
    # The views differ: a view's scores are not another's.
    assert np.abs(got[:, 0] - got[:, 1]).max() > 0.01 and np.abs(got[:, 1] - got[:, 2]).max() > 0.01


def test_fold_against_its_formula_term_by_term():
    """The fold against a NumPy loop of its formula, log p = -scale (sum_sim w (V_w - s) +
    sum_pen w s) + sum_dens w s and similarity sum_sim w s / sum_sim w V_w, over the default
    table (similarity, penalty and density terms), with one weight per view and per term and
    view."""
    table_terms = Settings().likelihood.terms
    kinds = {t.kind for t in table_terms}
    assert kinds == {"similarity", "penalty", "density"}
    rng = np.random.default_rng(0)
    scores = rng.uniform(0, 1, (5, len(table_terms))).astype(np.float32)
    for w in (np.array([0.5, 1.5]), rng.uniform(0.2, 2.0, (len(table_terms), 2))):
        totals = np.broadcast_to(w, (len(table_terms), 2)).sum(-1)
        want_ll, want_sim = [], []
        for row in scores.astype(np.float64):
            cost = density = top = norm = 0.0
            for i, t in enumerate(table_terms):
                if t.kind == "similarity":
                    cost += t.weight * (totals[i] - row[i])
                    top, norm = top + t.weight * row[i], norm + t.weight * totals[i]
                elif t.kind == "penalty":
                    cost += t.weight * row[i]
                else:
                    density += t.weight * row[i]
            want_ll.append(-20.0 * cost + density)
            want_sim.append(top / norm)
        ll, sim = terms.fold(
            table_terms, jnp.asarray(scores), jnp.asarray(w, jnp.float32), jnp.asarray(20.0)
        )
        np.testing.assert_allclose(np.asarray(ll), want_ll, rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(np.asarray(sim), want_sim, rtol=1e-5)


def test_share_views_keeps_each_terms_total_and_one_view_unchanged():
    u = jnp.asarray([1.0, 2.0, 1.0])
    seen = jnp.asarray([[1.0, 0.5, 0.0], [0.0, 0.0, 0.0], [0.2, 0.2, 0.2]])
    w = np.asarray(views.share_views(u, seen))
    np.testing.assert_allclose(w.sum(1), 4.0, rtol=1e-6)
    np.testing.assert_allclose(w[0], [2.0, 2.0, 0.0], rtol=1e-6)  # u*seen = 1, 1, 0, rescaled
    np.testing.assert_allclose(w[1], u)  # seen nowhere: the sequence's weights
    np.testing.assert_allclose(w[2], u, rtol=1e-6)  # seen alike everywhere: unchanged
    one = np.asarray(views.share_views(jnp.asarray([0.7]), jnp.asarray([[0.1], [0.9]])))
    np.testing.assert_allclose(one, 0.7, rtol=1e-6)


def _visibility(pose, camera=SPEC_CAMERA):
    s = Settings()
    cams = stack([camera_from_dict(camera)])
    pose = jnp.asarray(pose, jnp.float32)
    bones = jnp.linalg.norm(pose[1:] - pose[:-1], axis=-1)
    geometry = regions.Geometry(jnp.full((1, 2), 12.0), regions.depths(cams, pose))
    terms = tuple(t for t in s.likelihood.terms if t.name in ("upper_arm", "hand_disc"))
    seen = views.view_visibility(s.regions, terms, cams, pose, geometry, bones)
    return np.asarray(seen)[:, 0]


def test_visibility_of_a_limb_side_on_end_on_half_out_and_behind():
    elbow = SHOULDER + [0.0, 0.0, -300.0]
    side_on = _visibility([SHOULDER, elbow, elbow + [250.0, 0, 0]])
    assert side_on[0] == pytest.approx(1.0, abs=0.02) and side_on[1] == 1.0
    # An upper arm along the ray from the SPEC camera's centre (0, -3500, 1300) is end-on.
    ray = SHOULDER - np.array([0.0, -3500.0, 1300.0])
    end = SHOULDER - 300.0 * ray / np.linalg.norm(ray)
    end_on = _visibility([SHOULDER, end, end + [250, 0, 0]])
    assert end_on[0] < 0.01
    # At 45 degrees to the ray the projected length is cos(45) of side-on (perspective aside).
    tilted = _visibility([SHOULDER, SHOULDER + [0.0, -212.1, -212.1], SHOULDER + [250, -212, -212]])
    assert tilted[0] == pytest.approx(np.cos(np.pi / 4), abs=0.06)
    # A principal point moved so the image's left edge (u = 0) falls at world x = -200 at
    # 3.5 m depth: an upper arm from x = -350 to -50 there is half out of the image.
    k = [[1000.0, 0, 57.14], [0, 1000.0, 240], [0, 0, 1]]
    cam = dict(SPEC_CAMERA, K=k)
    s0 = np.array([-350.0, 0.0, 1300.0])
    half = _visibility([s0, s0 + [300.0, 0, 0], s0 + [300.0, 0, -250]], cam)
    assert half[0] == pytest.approx(0.5, abs=0.1)
    behind = dict(SPEC_CAMERA, t=[0.0, 1300.0, -100.0])
    assert _visibility([SHOULDER, elbow, elbow + [250.0, 0, 0]], behind)[0] == 0.0


def _factor_at(model, j, frames, truth, t):
    """Joint j's soft log-likelihood at frame t (the joints above it at their truth)."""
    current = jnp.asarray(truth[t], jnp.float32)
    dyn = model.init_state(jnp.asarray(truth[0], jnp.float32))
    weights = model.view_weights(model._factor(j)[1], current, dyn)
    ctx = JointContext(j, current, None, None, dyn, frames, root=j == 0)
    return ctx, model.soft_log_likelihood(ctx, weights)


def test_soft_likelihood_gradients_finite_at_borders_degenerate_and_behind(three_views):
    frames, cams, truth = three_views
    model = _model(Settings(), frames, cams, truth[0])
    current = jnp.asarray(truth[0], jnp.float32)
    _, ll = _factor_at(model, 2, frames, truth, 0)
    grad = jax.jit(jax.grad(ll))
    cam = cams[0]
    centre = -cam.R.T @ cam.t  # camera 0's centre
    points = {
        "far out of every image": current[2] + jnp.asarray([5000.0, 0.0, 0.0]),
        "at the elbow (a degenerate forearm)": current[1],
        "behind camera 0": jnp.asarray(centre - 200.0 * cam.R[2], jnp.float32),
        "at camera 0's centre": jnp.asarray(centre, jnp.float32),
    }
    # A point on the image border of view 0: the ray through pixel (0, 240) at the wrist's depth.
    depth = float(cam.R[2] @ truth[0, 2] + cam.t[2])
    k_inv = np.linalg.inv(cam.K)
    ray = k_inv @ [0.0, 240.0, 1.0]
    points["on view 0's border"] = jnp.asarray(cam.R.T @ (ray * depth - cam.t), jnp.float32)
    for name, p in points.items():
        g = np.asarray(grad(p))
        assert np.all(np.isfinite(g)), name


@pytest.fixture(scope="module")
def later_frame():
    """Three views: frame 0 (the scene's references are made from it) and frame 2."""
    videos, cams, truth = rendered_views(3, seed=3, views=3)
    pack = lambda t: jnp.stack([appearance.pack_rgb(jnp.asarray(v[t])) for v in videos])  # noqa: E731
    return pack(0), pack(2), cams, truth


@pytest.mark.parametrize("j", [0, 1, 2])
def test_each_joints_factor_gradient_matches_finite_differences(later_frame, j):
    """`jax.grad` of joint j's soft log-likelihood (the shoulder's template, upper arm and
    edges; the elbow's limbs, disc, edges and penalty; the wrist's) against central
    differences (h = 0.25 mm) at 10 points 12 mm from frame 2's truth. The function is
    piecewise smooth (bilinear sampling bends at pixel edges), so a difference across a bend
    disagrees. Measured at other points (seed 100): cosine >= 0.9 at 9-10 of 10 points per
    joint, never below 0.73; |gradient| / |differences| median 0.90-1.0. Bounds: >= 8 of 10
    at cosine >= 0.9, none below 0.5, the median ratio within [0.7, 1.4] (a term left out
    of the gradient, a flipped sign or a scaled one fails)."""
    frames0, frames, cams, truth = later_frame
    model = _model(Settings(), frames0, cams, truth[0])
    _, ll = _factor_at(model, j, frames, truth, 2)
    value, grad = jax.jit(ll), jax.jit(jax.grad(ll))
    h, eye = 0.25, jnp.eye(3, dtype=jnp.float32)
    rng = np.random.default_rng(7)
    cosines, ratios = [], []
    for _ in range(10):
        d = rng.normal(size=3)
        p = jnp.asarray(truth[2, j] + 12.0 * d / np.linalg.norm(d), jnp.float32)
        g = np.asarray(grad(p), np.float64)
        fd = np.array([float(value(p + h * e)) - float(value(p - h * e)) for e in eye]) / (2 * h)
        cosines.append(g @ fd / (np.linalg.norm(g) * np.linalg.norm(fd)))
        ratios.append(np.linalg.norm(g) / np.linalg.norm(fd))
    cosines = np.asarray(cosines)
    assert (cosines >= 0.9).sum() >= 8 and cosines.min() > 0.5, cosines
    assert 0.7 <= np.median(ratios) <= 1.4, ratios


def test_refinement_on_a_later_frame_raises_the_soft_likelihood_and_nears_the_truth(
    later_frame,
):
    """At frame 2 (references from frame 0), from the true wrist displaced by 12 fixed random
    offsets of 25 mm on its sphere: refinement moves (its soft likelihood strictly higher),
    stays on the sphere and ends nearer the truth. Measured on other offsets (seeds 111,
    112): higher in 12 of 12, nearer in 11 of 12, 7.8-8.6 mm nearer on average. Bounds:
    higher in >= 10, nearer in >= 9, >= 4 mm nearer on average."""
    frames0, frames, cams, truth = later_frame
    model = _model(Settings(refine_steps=8, refine_rate=6.0), frames0, cams, truth[0])
    ctx, ll = _factor_at(model, 2, frames, truth, 2)
    ll = jax.jit(ll)
    refine = jax.jit(lambda p: model.refine(ctx, p))
    rng = np.random.default_rng(11)
    bone = float(np.linalg.norm(truth[0, 2] - truth[0, 1]))  # the model's, from frame 0's pose
    higher, nearer, gains = 0, 0, []
    for _ in range(12):
        d = rng.normal(size=3)
        start = truth[2, 2] + 25.0 * d / np.linalg.norm(d)
        start = truth[2, 1] + bone * (start - truth[2, 1]) / np.linalg.norm(start - truth[2, 1])
        start = jnp.asarray(start, jnp.float32)
        out, moved = refine(start)
        assert float(moved) == pytest.approx(float(jnp.linalg.norm(out - start)), abs=1e-4)
        assert float(jnp.linalg.norm(out - truth[2, 1])) == pytest.approx(bone, rel=1e-4)
        higher += float(ll(out)) > float(ll(start))
        gain = np.linalg.norm(start - truth[2, 2]) - np.linalg.norm(out - truth[2, 2])
        nearer += gain > 0
        gains.append(gain)
    assert higher >= 10 and nearer >= 9 and np.mean(gains) >= 4.0, (higher, nearer, gains)


# The options off by default (each measured and kept as an option: docs/settings.md).
OPTIONS = {
    "refinement": dict(refine_steps=2),
    "annealed layers": dict(layers=2),
    "image-driven proposals": dict(image_fraction=0.25, image_term="forearm"),
    "views summed": dict(view_weighting="none"),
}


@pytest.fixture(scope="module")
def two_views():
    videos, cams, truth = rendered_views(6, seed=5, views=2, scale=0.5)
    return hjm.Sequence.from_arrays(videos, cams, truth[0], truth=truth)


def test_every_option_at_once_runs_with_the_default_table_in_the_scan_without_recompiling(
    two_views,
):
    s = Settings(**{k: v for change in OPTIONS.values() for k, v in change.items()})
    assert s.likelihood.terms == Settings().likelihood.terms
    first = hjm.track(two_views, particles=16, settings=s, seed=0)
    assert np.all(np.isfinite(first.joints))
    # Refinement reports how far it moved each estimate (frame 0 is the given pose).
    refined = first.info["refined"]
    assert refined.shape == first.info["ess"].shape and np.all(refined[0] == 0)
    assert np.all(refined >= 0) and refined[1:].max() > 0
    with count_compiles() as n:
        again = hjm.track(two_views, particles=16, settings=s, seed=1)
    assert n[0] == 0
    assert not np.array_equal(first.joints, again.joints)


@pytest.mark.parametrize("name", list(OPTIONS))
def test_each_option_changes_the_track(two_views, name):
    """Each option alone against the same run without it (the seed's table: a short
    compilation; the options' code is the same with any table): the option reaches the
    filter and acts."""
    base = hjm.track(two_views, particles=16, settings=Settings(terms=SEED_TERMS), seed=0)
    s = Settings(terms=SEED_TERMS, **OPTIONS[name])
    changed = hjm.track(two_views, particles=16, settings=s, seed=0)
    assert np.all(np.isfinite(changed.joints))
    assert np.abs(changed.joints[1:] - base.joints[1:]).max() > 0.01, name


@pytest.mark.parametrize(
    "change",
    [
        dict(view_weighting="all"),
        dict(refine_steps=-1),
        dict(refine_rate=0.0),
        dict(refine_decay=1.5),
        dict(view_weighting="discrimination"),
        # drawn where the image looks like a term the table does not have: refused, not
        # silently off
        dict(terms=SEED_TERMS, image_fraction=0.25),
    ],
)
def test_bad_refinement_settings_are_refused(change):
    with pytest.raises(hjm.InputError):
        Settings(**change).validate()


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _scene_of(static, ch, keypoints, frames, cams, pose, traced):
    weights = jnp.ones(cams.R.shape[0], jnp.float32)
    return make_scene(static, ch, frames, cams, pose, weights, traced, keypoints)


def _keypoint_scene(settings, ch, keypoints, frames, cams, pose):
    """A scene as the tracker builds it: static settings apart from the traced numbers."""
    return _scene_of(settings.static(), ch, keypoints, frames, cams, pose, settings.traced())


def test_template_weight_fades_with_the_shoulders_travel(three_views):
    """`Appearance.template_fade` k: with several views and keypoints the shoulder template's
    weight is exp(-(d / (k side))^2), d the previous shoulder estimate's distance from frame
    0's and side the template's in mm (frame-0 width x depth / focal length, by hand here);
    it scales the template's row of the gated weights and no other; one view, no keypoints
    or k = 0 leave the weight 1."""
    frames, cams, truth = three_views
    pose = jnp.asarray(truth[0], jnp.float32)
    ch = chain("tracked")

    def model(settings, views=3, keypoints=True):
        scene = _keypoint_scene(settings, ch, keypoints, frames[:views], stack(cams[:views]), pose)
        return ArmModel(scene, settings, ch, keypoints)

    fading = model(Settings(appearance=Appearance(template_fade=0.7)))
    g = fading.scene.geometry
    side = Settings().regions.template_scale * float(g.widths[0, 0]) * float(g.depths0[0, 0])
    side /= float(cams[0].K[0][0])
    assert 40 < side < 400, side  # a shoulder template's side, mm
    weight = jax.jit(fading._template_weight)
    for d in (0.0, 0.3 * side, 0.7 * side, 1.5 * side):
        moved = fading.init_state(pose.at[0, 1].add(d))  # the previous estimate moved by d
        want = np.exp(-((d / (0.7 * side)) ** 2))
        assert float(weight(moved)) == pytest.approx(want, abs=1e-5)
    which = tuple(range(len(fading.table.terms)))
    template = [t.region == "template" for t in fading.table.terms]
    assert sum(template) == 1
    state = fading.init_state(pose)
    assert float(weight(state)) == 1.0
    full = np.asarray(fading._gated(which, fading.scene.view_weights, state))
    moved = fading.init_state(pose.at[0, 1].add(0.7 * side))
    faded = np.asarray(fading._gated(which, fading.scene.view_weights, moved))
    np.testing.assert_allclose(faded[template], np.exp(-1.0) * full[template], rtol=1e-6)
    np.testing.assert_array_equal(faded[~np.asarray(template)], full[~np.asarray(template)])
    for other in (
        model(Settings(appearance=Appearance(template_fade=0.7)), views=1),
        model(Settings(appearance=Appearance(template_fade=0.7)), keypoints=False),
        model(Settings(appearance=Appearance(template_fade=0.0))),
    ):
        assert not other._fades_templates()
        moved = other.init_state(pose.at[0, 1].add(side))
        assert float(jax.jit(other._template_weight)(moved)) == 1.0


def test_keypoint_scale_replaces_the_scale_where_keypoints_are_scored(three_views):
    """`Likelihood.keypoint_scale` is the scene's inverse temperature where the table scores
    keypoints; `scale` without keypoints, or with keypoints whose terms are all switched
    off; both traced: one compiled scene program serves every value."""
    frames, cams, truth = three_views
    pose = jnp.asarray(truth[0], jnp.float32)
    ch = chain("tracked")
    base = Settings().replace(likelihood_scale=16.0)
    s = base.replace(likelihood=base.likelihood._replace(keypoint_scale=7.0))
    no_density = s.replace(terms=tuple(t for t in s.likelihood.terms if t.kind != "density"))

    def scale(settings, keypoints):
        scene = _keypoint_scene(settings, ch, keypoints, frames, stack(cams), pose)
        return float(scene.likelihood_scale)

    assert scale(s, True) == 7.0
    assert scale(s, False) == 16.0
    assert scale(no_density, True) == 16.0
    with count_compiles() as compiled:
        other = s.replace(likelihood=s.likelihood._replace(keypoint_scale=3.0))
        assert scale(other, True) == 3.0
    assert compiled[0] == 0
