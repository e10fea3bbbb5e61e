"""Views weighted by what they see, gradient refinement through the soft histogram, and the
resample-move MCMC kernel: each against an independent reference or a property it must have."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SPEC_CAMERA, count_compiles, rendered_views

import hjm_jax as hjm
from hjm_jax.arm import appearance, regions, terms, views
from hjm_jax.arm.model import ArmModel
from hjm_jax.arm.projection import stack
from hjm_jax.arm.scene import make_scene
from hjm_jax.data.calibration import camera_from_dict
from hjm_jax.filters.base import JointContext
from hjm_jax.joints import chain
from hjm_jax.settings import SEED_TERMS, Settings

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
    0's widths in both, so the scenes differ only in their views."""
    frames, cams, truth = three_views
    s = Settings(width_with_depth_views=False)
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


def test_fold_with_per_term_weights_matches_broadcast_view_weights():
    table_terms = Settings().likelihood.terms
    rng = np.random.default_rng(0)
    scores = jnp.asarray(rng.uniform(0, 1, (5, len(table_terms))), jnp.float32)
    w = jnp.asarray([0.5, 1.5], jnp.float32)
    a = terms.fold(table_terms, scores, w, jnp.asarray(20.0))
    per_term = jnp.broadcast_to(w, (len(table_terms), 2))
    b = terms.fold(table_terms, scores, per_term, jnp.asarray(20.0))
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6)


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


def test_soft_likelihood_gradients_finite_at_borders_degenerate_and_behind(three_views):
    frames, cams, truth = three_views
    model = _model(Settings(), frames, cams, truth[0])
    current = jnp.asarray(truth[0], jnp.float32)
    dyn = model.init_state(current)
    weights = model.view_weights(model._factor(2)[1], current)
    ll = model.soft_log_likelihood(JointContext(2, current, None, None, dyn, frames), weights)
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


def test_refinement_raises_the_soft_likelihood_and_moves_towards_the_truth(three_views):
    """From the true wrist displaced by 12 fixed random offsets of 25 mm (on its sphere):
    the refined wrist's soft likelihood is never below the start's (the best point is kept)
    and it ends nearer the truth in at least 9 of the 12 (measured: 12 of 12)."""
    frames, cams, truth = three_views
    s = Settings(refine_steps=8, refine_rate=6.0)
    model = _model(s, frames, cams, truth[0])
    current = jnp.asarray(truth[0], jnp.float32)
    dyn = model.init_state(current)
    weights = model.view_weights(model._factor(2)[1], current)
    ctx = JointContext(2, current, None, None, dyn, frames)
    ll = jax.jit(model.soft_log_likelihood(ctx, weights))
    refine = jax.jit(lambda p: model.refine(ctx, p))
    rng = np.random.default_rng(11)
    bone = float(np.linalg.norm(truth[0, 2] - truth[0, 1]))
    closer = 0
    for _ in range(12):
        d = rng.normal(size=3)
        start = truth[0, 2] + 25.0 * d / np.linalg.norm(d)
        start = truth[0, 1] + bone * (start - truth[0, 1]) / np.linalg.norm(start - truth[0, 1])
        start = jnp.asarray(start, jnp.float32)
        out, moved = refine(start)
        assert float(ll(out)) >= float(ll(start))
        assert float(moved) == pytest.approx(float(jnp.linalg.norm(out - start)), abs=1e-4)
        assert float(jnp.linalg.norm(out - current[1])) == pytest.approx(bone, rel=1e-4)
        closer += np.linalg.norm(out - truth[0, 2]) < np.linalg.norm(start - truth[0, 2])
    assert closer >= 9


def test_tracking_with_every_new_option_runs_in_the_scan_without_recompiling():
    """Every setting at its default but the term table, the seed's: the options' code paths
    are the same with any table, and the default table's gradients (finite, raising the soft
    likelihood) are tested above. With the default table this program took
    77 s to compile, with the seed's 42 s."""
    videos, cams, truth = rendered_views(6, seed=5, views=2)
    seq = hjm.Sequence.from_arrays(videos, cams, truth[0], truth=truth)
    s = Settings(
        terms=SEED_TERMS,
        refine_steps=2,
        layers=2,
        image_fraction=0.25,
        view_weighting="none",
    )
    first = hjm.track(seq, particles=16, settings=s, seed=0)
    assert np.all(np.isfinite(first.joints))
    # Refinement reports how far it moved each estimate (frame 0 is the given pose).
    refined = first.info["refined"]
    assert refined.shape == first.info["ess"].shape and np.all(refined[0] == 0)
    assert np.all(refined >= 0) and refined[1:].max() > 0
    with count_compiles() as n:
        again = hjm.track(seq, particles=16, settings=s, seed=1)
    assert n[0] == 0
    assert not np.array_equal(first.joints, again.joints)


@pytest.mark.parametrize(
    "change",
    [
        dict(view_weighting="all"),
        dict(refine_steps=-1),
        dict(refine_rate=0.0),
        dict(refine_decay=1.5),
        dict(view_weighting="discrimination"),
    ],
)
def test_bad_refinement_settings_are_refused(change):
    with pytest.raises(hjm.InputError):
        Settings(**change).validate()
