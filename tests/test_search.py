"""The motion-shaped proposal: the residuals' running covariance against a NumPy loop, the
proposal covariance against its formula, one view's depth shrink, the cap, and the noise
`perturb` draws against the covariance it claims."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SPEC_CAMERA

from hjm_jax.arm.dynamics import SURPRISE_RATE, init_velocity, update_velocity
from hjm_jax.arm.model import ArmModel
from hjm_jax.arm.projection import stack
from hjm_jax.arm.scene import make_scene
from hjm_jax.data.calibration import camera_from_dict
from hjm_jax.filters.base import JointContext
from hjm_jax.joints import ARM_PARENTS, chain
from hjm_jax.settings import Settings

POSE = np.array([[-200.0, 0.0, 1450.0], [-200.0, 0.0, 1150.0], [50.0, 0.0, 1150.0]])


def test_surprise_is_the_running_covariance_of_the_prediction_residuals():
    """Against a NumPy loop that predicts for itself: with the constant-velocity model the
    prediction is the last relative velocity (clipped to max_speed, none before the first),
    and the surprise is the running covariance of what each frame's relative velocity
    differs from the prediction made the frame before."""
    rng = np.random.default_rng(0)
    est = POSE + np.cumsum(rng.normal(0, 8, (20, 3, 3)), axis=0)
    est[12] += [[0.0, 0.0, 0.0], [90.0, 0.0, 0.0], [0.0, 0.0, 0.0]]  # one step past max_speed
    state = init_velocity(jnp.asarray(est[0], jnp.float32), 16)
    want, predicted = np.zeros((3, 3, 3)), np.zeros((3, 3))
    for t in range(1, 20):
        state = update_velocity(
            state,
            jnp.asarray(est[t], jnp.float32),
            ARM_PARENTS,
            model="constant",
            ridge=0.1,
            max_root=0.98,
            max_speed=80.0,
        )
        v = est[t] - est[t - 1]
        rel = v - np.stack([np.zeros(3), v[0], v[1]])
        r = rel - predicted
        want = (1 - SURPRISE_RATE) * want + SURPRISE_RATE * r[:, :, None] * r[:, None, :]
        norm = np.linalg.norm(rel, axis=-1, keepdims=True)
        predicted = rel * np.minimum(1.0, 80.0 / norm)
        np.testing.assert_allclose(np.asarray(state.mean), predicted, rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose(np.asarray(state.surprise), want, rtol=1e-3, atol=1e-2)


def _model(settings, views=1):
    cams = []
    for v in range(views):
        d = dict(SPEC_CAMERA)
        angle = np.deg2rad(50.0 * v)
        turn = np.array(
            [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
        )
        d["R"] = (np.asarray(SPEC_CAMERA["R"]) @ turn).tolist()
        cams.append(camera_from_dict(d))
    frames = jnp.full((views, 480, 640), 0x606060, jnp.uint32)
    ch = chain("tracked")
    pose = jnp.asarray(POSE, jnp.float32)
    scene = jax.jit(make_scene, static_argnums=(0, 1))(
        settings, ch, frames, stack(cams), pose, jnp.ones(views), settings.traced()
    )
    return ArmModel(scene, settings, ch)


def _dynamics(model, surprise, mean):
    state = model.init_state(jnp.asarray(POSE, jnp.float32))
    velocity = state.velocity._replace(
        surprise=jnp.asarray(surprise, jnp.float32), mean=jnp.asarray(mean, jnp.float32)
    )
    return state._replace(velocity=velocity)


def _spd(rng):
    a = rng.normal(0, 6, (3, 3))
    return a @ a.T


@pytest.mark.parametrize("views", [1, 3])
def test_motion_proposal_covariance_matches_its_formula(views):
    rng = np.random.default_rng(1)
    s = Settings(proposal="motion", motion_gain=1.5, motion_along=0.4, motion_depth=0.3)
    model = _model(s, views)
    surprise = np.stack([_spd(rng) for _ in range(3)])
    mean = rng.normal(0, 20, (3, 3))
    dyn = _dynamics(model, surprise, mean)
    rot = np.asarray(SPEC_CAMERA["R"])
    for j in (1, 2):
        m = mean[j].copy()
        if views == 1:  # the predicted velocity's depth is damped (depth_velocity_gain 0)
            m = m - (m @ rot[2]) * rot[2]
        motion = 1.5 * surprise[j] + 0.16 * np.outer(m, m)
        if views == 1:
            shrink = np.diag([1.0, 1.0, 0.3])
            motion = rot.T @ shrink @ rot @ motion @ rot.T @ shrink @ rot
        want = np.diag(s.dynamics.step_variance) + motion + 1e-3 * np.eye(3)
        tril = np.asarray(model.noise_tril(j, dyn))
        np.testing.assert_allclose(tril @ tril.T, want, rtol=1e-4, atol=1e-3)
    fixed = _model(Settings(proposal="fixed"), views)
    np.testing.assert_allclose(
        np.asarray(fixed.noise_tril(2, _dynamics(fixed, surprise, mean))),
        np.diag(np.sqrt(Settings().dynamics.step_variance)),
    )


def test_motion_proposal_is_capped():
    s = Settings(proposal="motion", motion_max=20.0)
    model = _model(s, 3)
    dyn = _dynamics(model, np.broadcast_to(1e6 * np.eye(3), (3, 3, 3)), np.zeros((3, 3)))
    tril = np.asarray(model.noise_tril(2, dyn))
    added = np.trace(tril @ tril.T) - np.sum(s.dynamics.step_variance)
    assert added == pytest.approx(3 * 20.0**2, rel=1e-3)


def test_perturb_draws_the_covariance_it_claims():
    """The shoulder (no sphere): 20 000 draws' covariance is the tril's within 5 % (a sample
    variance's relative std is sqrt(2/n) = 1 %)."""
    rng = np.random.default_rng(2)
    model = _model(Settings(proposal="motion"), 1)
    dyn = _dynamics(model, np.stack([_spd(rng) for _ in range(3)]), rng.normal(0, 20, (3, 3)))
    x = jnp.broadcast_to(jnp.asarray(POSE[0], jnp.float32), (20_000, 3))
    ctx = JointContext(0, jnp.asarray(POSE, jnp.float32), None, None, dyn, None)
    drawn = np.asarray(model.perturb(jax.random.PRNGKey(0), ctx, x, 1.5))
    tril = np.asarray(model.noise_tril(0, dyn))
    want = 1.5**2 * tril @ tril.T
    got = np.cov((drawn - POSE[0]).T)
    scale = np.sqrt(np.outer(np.diag(want), np.diag(want)))
    assert np.all(np.abs(got - want) < 0.05 * scale)


@pytest.mark.parametrize("views", [1, 3])
def test_wide_draws_are_a_share_of_the_prior_with_several_views_only(views):
    """With several views each wrist particle is redrawn `wide_sigma` mm per axis around its
    prediction with probability `wide_fraction`, back on its sphere, and the weights need no
    correction. 20 000 draws: the share within 4 binomial std (0.012); the redrawn ones'
    mean distance from the prediction that of a 2D Gaussian's radius, sigma sqrt(pi / 2),
    within 5 % (its std over ~5 000 draws is 0.7 %; the sphere changes it by under 1 %, as
    measured). With one view the draw is `perturb`'s, particle for particle."""
    s = Settings(proposal="fixed", wide_fraction=0.25, wide_sigma=40.0)
    model = _model(s, views)
    dyn = _dynamics(model, np.zeros((3, 3, 3)), np.zeros((3, 3)))
    n = 20_000
    means = jnp.broadcast_to(jnp.asarray(POSE[2], jnp.float32), (n, 3))
    parent = jnp.broadcast_to(jnp.asarray(POSE[1], jnp.float32), (n, 3))
    key = jax.random.PRNGKey(4)
    current = jnp.asarray(POSE, jnp.float32)
    ctx = JointContext(2, current, parent, parent, dyn, None)
    narrow = np.asarray(model.perturb(key, ctx, means, 1.0))
    x, correction = model.propose(key, ctx, means, 1.0)
    x = np.asarray(x)
    np.testing.assert_array_equal(np.asarray(correction), 0.0)
    moved = np.any(x != narrow, axis=1)
    if views == 1:
        assert not moved.any()
        return
    assert abs(moved.mean() - 0.25) < 4 * np.sqrt(0.25 * 0.75 / n)
    bone = np.linalg.norm(POSE[2] - POSE[1])
    np.testing.assert_allclose(np.linalg.norm(x[moved] - POSE[1], axis=1), bone, rtol=1e-4)
    dist = np.linalg.norm(x[moved] - POSE[2], axis=1)
    assert dist.mean() == pytest.approx(40.0 * np.sqrt(np.pi / 2), rel=0.05)
    # The narrow draws stay narrow: eq. (8)'s 6.3 mm per axis.
    assert np.linalg.norm(x[~moved] - POSE[2], axis=1).mean() < 15.0
