"""The arm model: the seed's dynamics and the table of likelihood terms as a `ChainModel`.

Tracked joints are the shoulder, elbow and wrist with `root="tracked"`, or the elbow and wrist
with the shoulder fixed at its initial position (`root="fixed"`, the seed's eq. 13). Every
kernel is written for one particle and `vmap`ped here, at the model's boundary.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import lax
from jaxtyping import Array, Float, PRNGKeyArray, UInt32

from hjm_jax.arm import appearance, likelihood, seeding
from hjm_jax.arm.dynamics import VelocityState, init_velocity, update_velocity
from hjm_jax.arm.kinematics import sphere_project
from hjm_jax.data.calibration import Camera
from hjm_jax.filters.base import Scored, weighted_mean, weighted_mode
from hjm_jax.joints import ARM_PARENTS, Chain
from hjm_jax.settings import Settings

Frames = UInt32[Array, "views height width"]


class Scene(NamedTuple):
    """Per-sequence arrays the arm model reads (traced, so new sequences do not recompile).

    Attributes:
        cameras: the views, stacked (arrays with a leading view axis V).
        references: (V, R, bins^3) reference histograms of the term table's reference regions.
        templates: (V, R, S, 4) frame 0's colours (and inside flags) at the samples of the
            table's template references.
        bones: (2,) upper-arm and forearm lengths, mm.
        shoulder: (3,) the initial shoulder, the fixed root of `root="fixed"`.
        root_scale: (3, 3) square root of a tracked shoulder's proposal covariance.
        geometry: the limbs' apparent widths and depths at frame 0, which size the regions.
        view_weights: (V,) each view's weight in the likelihood.
        gates: (V, T) a weight per view and term of the table: 1, but for a penalty against
            an image reference 1 - its score at frame 0's given pose (`penalty_gate`).
        likelihood_scale: the likelihood's inverse temperature (`Settings.likelihood_scale`).
        lost_similarity: a joint is lost below this best similarity.
    """

    cameras: Camera
    references: Float[Array, "views references cells"]
    templates: Float[Array, "views references samples 4"]
    bones: Float[Array, " 2"]
    shoulder: Float[Array, " 3"]
    root_scale: Float[Array, "3 3"]
    geometry: likelihood.Geometry
    view_weights: Float[Array, " views"]
    gates: Float[Array, "views terms"]
    likelihood_scale: Float[Array, ""]
    lost_similarity: Float[Array, ""]


def make_scene(
    settings: Settings,
    chain: Chain,
    frame0: Frames,
    cameras: Camera,
    pose: Float[Array, "3 3"],
    view_weights: Float[Array, " views"],
    traced: dict[str, Array],
) -> Scene:
    """The scene of a sequence: references from frame 0 and its given pose, bone lengths,
    the proposal shape, and the traced settings."""
    table = likelihood.term_table(settings, chain)
    bones = jnp.linalg.norm(pose[1:] - pose[:-1], axis=-1)
    if settings.measure_width:
        widths = likelihood.measure_widths(settings, frame0, cameras, pose, bones)
    else:
        widths = jnp.full((cameras.R.shape[0], 2), settings.arm_height, jnp.float32)
    geometry = likelihood.Geometry(widths, likelihood.depths(cameras, pose))
    references = likelihood.reference_histograms(settings, table, frame0, cameras, pose, geometry)
    templates = likelihood.reference_templates(settings, table, frame0, cameras, pose, geometry)
    return Scene(
        cameras=cameras,
        references=references,
        templates=templates,
        bones=bones,
        shoulder=pose[0],
        root_scale=root_scale_tril(settings, cameras.R[0]),
        geometry=geometry,
        view_weights=view_weights,
        gates=penalty_gates(
            settings, table, frame0, cameras, references, pose, geometry, templates
        ),
        likelihood_scale=jnp.asarray(traced["likelihood_scale"], jnp.float32),
        lost_similarity=jnp.asarray(traced["lost_similarity"], jnp.float32),
    )


def penalty_gates(
    settings, table, frame0, cameras, references, pose, geometry, templates
) -> Float[Array, "views terms"]:
    """(V, T): 1 for every term but a penalty against an image reference, which gets 1 - its
    score at frame 0's given pose in that view. A penalty is a claim about this subject
    ("beyond the wrist is not the forearm"); where it already fires at the true pose (a
    hand as bare as the forearm) it would hold the truth back, and counts only as far as it
    does not."""
    num_views, num_terms = cameras.R.shape[0], len(table.terms)
    gated = [
        i
        for i, t in enumerate(table.terms)
        if settings.penalty_gate
        and t.kind == "penalty"
        and t.region in likelihood.HISTOGRAM_REGIONS
        and table.reference_of[i] >= 0
    ]
    gates = jnp.ones((num_views, num_terms), jnp.float32)
    if not gated:
        return gates
    scores = likelihood.view_scores(
        settings,
        table,
        tuple(gated),
        frame0,
        cameras,
        references,
        pose,
        None,
        geometry,
        templates,
    )
    return gates.at[:, np.asarray(gated)].set(jnp.clip(1.0 - scores, 0.0, 1.0).T)


def root_scale_tril(
    settings: Settings, camera_rotation: Float[Array, "3 3"]
) -> Float[Array, "3 3"]:
    """Square root of the shoulder proposal: wide across the first view, narrow along it."""
    std = jnp.sqrt(
        jnp.array(
            [settings.root_sigma_across, settings.root_sigma_across, settings.root_sigma_along],
            jnp.float32,
        )
    )
    # Covariance R^T diag(s^2) R; R^T diag(s) is a square root of it (lower-triangularity is
    # not needed by `perturb`).
    return camera_rotation.T * std[None, :]


class ArmState(NamedTuple):
    """What the arm model carries from frame to frame: the velocity model, and the reference
    histograms and templates (the scene's, drifting when `Settings.drift` > 0)."""

    velocity: VelocityState
    references: Float[Array, "views references cells"]
    templates: Float[Array, "views references samples 4"]


class ArmModel:
    """The arm as a `ChainModel` over `chain`'s tracked joints, reading `scene`.

    Built inside the jitted programs: `settings` and `chain` are static, `scene` is traced.
    """

    def __init__(self, scene: Scene, settings: Settings, chain: Chain):
        self.scene, self.settings, self.chain = scene, settings, chain
        self.parents = chain.parents
        self.lost_similarity = scene.lost_similarity
        self.table = likelihood.term_table(settings, chain)
        self.step_tril = jnp.diag(jnp.sqrt(jnp.asarray(settings.sigma, jnp.float32)))
        # One view sees little of depth: several settings act differently there.
        self.one_view = scene.references.shape[0] == 1
        self.depth_gain = settings.depth_velocity_gain if self.one_view else 1.0

    # Dynamics.

    def init_dynamics(self, estimates: Float[Array, "joints 3"]) -> ArmState:
        return ArmState(
            init_velocity(estimates, self.settings.ar_history),
            self.scene.references,
            self.scene.templates,
        )

    def update_dynamics(self, state: ArmState, estimates, lost, obs) -> ArmState:
        velocity = self._update_velocity(state.velocity, estimates, lost)
        return ArmState(
            velocity=velocity,
            references=self._drift(state.references, estimates, lost, obs),
            templates=self._drift_templates(state.templates, velocity, estimates, lost, obs),
        )

    def _drift(self, references, estimates, lost, obs):
        """Appearance drift (Nummiaro et al. 2002): each reference region's histogram at this
        frame's estimate is blended in at rate `drift`, where it still looks like the
        reference (similarity >= `drift_gate`) and no joint is lost; otherwise the
        reference stays."""
        s = self.settings
        if s.drift <= 0:
            return references
        pose = self._arm_pose(estimates)
        now = likelihood.reference_histograms(
            s, self.table, obs, self.scene.cameras, pose, self.scene.geometry
        )
        sim = appearance.bhattacharyya(now, references)
        ok = (sim >= s.drift_gate) & ~jnp.any(lost)
        blended = (1.0 - s.drift) * references + s.drift * now
        return jnp.where(ok[..., None], blended, references)

    def _drift_templates(self, templates, velocity: VelocityState, estimates, lost, obs):
        """Templates that follow a travelling body: a body crossing the view is seen from a
        changing angle, so what surrounds the shoulder in the image (the torso behind it,
        the background) slides against it by parallax, in proportion to the distance
        travelled. Each template's colours at this frame's estimate are blended in at a
        rate of `template_drift` per template side the shoulder travels (its predicted
        speed, so a standing body's template stays frame 0's), where both frames see the
        sample, the template still matches (similarity >= `template_gate`) and no joint
        is lost. With one view only: several views pin the shoulder between them, and there
        each view's parallax differs (measured: drift hurt there)."""
        s = self.settings
        if s.template_drift <= 0 or not self.chain.root_tracked or not self.one_view:
            return templates
        scene = self.scene
        pose = self._arm_pose(estimates)
        now = likelihood.reference_templates(
            s, self.table, obs, scene.cameras, pose, scene.geometry
        )
        seen = now[..., 3] * templates[..., 3]
        kernel = likelihood.template_kernel(s)
        sim = likelihood.template_similarity(s, now[..., :3], now[..., 3], templates, kernel)
        # The template's side in mm at the shoulder's frame-0 depth, in the first view.
        side = (
            s.template_scale
            * scene.geometry.widths[0, 0]
            * scene.geometry.depths0[0, 0]
            / scene.cameras.K[0, 0, 0]
        )
        speed = jnp.linalg.norm(velocity.mean[0])
        rate = jnp.minimum(1.0, s.template_drift * speed / jnp.maximum(side, 1.0))
        ok = (sim >= s.template_gate) & ~jnp.any(lost)
        step = jnp.where(ok[..., None, None], rate * seen[..., None], 0.0)
        colours = templates[..., :3] + step * (now[..., :3] - templates[..., :3])
        return jnp.concatenate([colours, templates[..., 3:]], axis=-1)

    def _update_velocity(self, dynamics: VelocityState, estimates, lost) -> VelocityState:
        s = self.settings
        new = update_velocity(
            dynamics,
            estimates,
            self.parents,
            model=s.velocity,
            ridge=s.ar_ridge,
            max_root=s.ar_max_root,
            max_speed=s.max_speed,
        )
        # A lost joint holds still: no velocity is predicted for it, and its lost frames'
        # motion (not observed) stays out of the history the velocity model is fitted on and
        # of its residuals.
        return new._replace(
            history=jnp.where(lost[None, :, None], dynamics.history, new.history),
            mean=jnp.where(lost[:, None], 0.0, new.mean),
            surprise=jnp.where(lost[:, None, None], dynamics.surprise, new.surprise),
        )

    def _relative_mean(self, state: ArmState, j: int) -> Float[Array, " 3"]:
        """Joint j's predicted velocity relative to its parent (depth damped in one view)."""
        mean = state.velocity.mean[j]
        axis = self.scene.cameras.R[0, 2]
        return mean - (1.0 - self.depth_gain) * (mean @ axis) * axis

    def predict(self, j, x, parent_prev, parent_now, dynamics):
        """Eq. (8)'s drift: the joint's own relative velocity, plus its parent's motion."""
        mean = self._relative_mean(dynamics, j)
        if parent_now is None:  # a chain root, or the elbow below a fixed shoulder
            return x + mean
        return x + (parent_now - parent_prev + mean)

    def noise_tril(self, j, dynamics: ArmState) -> Float[Array, "3 3"]:
        """Square root of joint j's proposal covariance this frame, before the recovery's
        `spread`: eq. (8)'s (the shoulder's shaped across / along the first view), plus with
        `proposal="motion"` the velocity model's recent residuals and a spread along the
        predicted velocity, their depth part shrunk in one view, capped at `motion_max`."""
        s = self.settings
        base = self.scene.root_scale if self.chain.tracked[j] == 0 else self.step_tril
        if s.proposal == "fixed":
            return base
        mean = self._relative_mean(dynamics, j)
        motion = s.motion_gain * dynamics.velocity.surprise[j] + s.motion_along**2 * (
            mean[:, None] * mean[None, :]
        )
        if self.one_view:
            rotation = self.scene.cameras.R[0]
            shrink = jnp.asarray([1.0, 1.0, s.motion_depth], jnp.float32)
            in_camera = rotation @ motion @ rotation.T * shrink[:, None] * shrink[None, :]
            motion = rotation.T @ in_camera @ rotation
        cap = 3.0 * s.motion_max**2
        motion = motion * jnp.minimum(1.0, cap / jnp.maximum(jnp.trace(motion), 1e-6))
        cov = base @ base.T + motion + 1e-3 * jnp.eye(3, dtype=jnp.float32)
        return jnp.linalg.cholesky(cov)

    def perturb(self, key: PRNGKeyArray, j, x, parent_now, spread, dynamics):
        """Eq. (8)'s noise, then eq. (9): back onto the bone-length sphere (not the root)."""
        z = jax.random.normal(key, x.shape, x.dtype)
        return self._moved(j, x, z, parent_now, spread, dynamics)

    def _moved(self, j, x, z, parent_now, spread, dynamics):
        """`perturb` given its standard normal draws `z`."""
        x = x + z @ (spread * self.noise_tril(j, dynamics)).T
        return self._onto_sphere(j, x, parent_now)

    def _onto_sphere(self, j, x, parent_now):
        """Eq. (9): points back onto joint j's bone-length sphere (a tracked root: as they are)."""
        arm_joint = self.chain.tracked[j]
        if arm_joint == 0:
            return x
        if parent_now is None:
            parent_now = jnp.broadcast_to(self.scene.shoulder, x.shape)
        radius = self.scene.bones[arm_joint - 1]
        return jax.vmap(sphere_project, in_axes=(0, 0, None))(x, parent_now, radius)

    def propose(self, key, j, means, parent_now, spread, current, dynamics, obs):
        """The first layer's draw: `perturb` for most particles; with several views a share
        `wide_fraction` of an arm joint's drawn `wide_sigma` mm per axis around the
        prediction instead (the dynamics are that mixture, drawn from itself: no
        correction); and, for the joint of `image_term`, a share `image_fraction` drawn
        from the image (`seeding`), with every particle's log(prior / proposal) under the
        mixture. A particle is narrow or wide, never both, so one standard normal draw
        serves either."""
        s = self.settings
        z = jax.random.normal(key, means.shape, means.dtype)
        x = self._moved(j, means, z, parent_now, spread, dynamics)
        zeros = jnp.zeros(x.shape[0], x.dtype)
        arm_joint = self.chain.tracked[j]
        if arm_joint == 0:
            return x, zeros
        wide = 0.0 if self.one_view else s.wide_fraction
        if wide > 0:
            far = self._onto_sphere(j, means + s.wide_sigma * z, parent_now)
            pick = jax.random.uniform(jax.random.fold_in(key, 2), (x.shape[0],), x.dtype)
            x = jnp.where((pick < wide)[:, None], far, x)
        image = self._image_term()
        num = int(round(s.image_fraction * x.shape[0]))
        if image is None or arm_joint != max(image[1].joints) or num == 0:
            return x, zeros
        index, term = image
        cam = jax.tree.map(lambda a: a[0], self.scene.cameras)
        reference = dynamics.references[0, self.table.reference_of[index]]
        centre, radius = self._sphere(arm_joint, current)
        win = seeding.window(s, cam, obs[0], reference, centre, radius)
        drawn = seeding.draw(jax.random.fold_in(key, 1), cam, win, centre, radius, num)
        usable = jnp.any(jnp.isfinite(win.log_prob))
        mixed = jnp.concatenate([x[: x.shape[0] - num], drawn], axis=0)
        tril = spread * self.noise_tril(j, dynamics)
        log_p = seeding.log_dynamics_density(mixed, means, centre, radius, tril)
        if wide > 0:
            wide_tril = s.wide_sigma * jnp.eye(3, dtype=x.dtype)
            log_w = seeding.log_dynamics_density(mixed, means, centre, radius, wide_tril)
            log_p = jnp.logaddexp(jnp.log1p(-wide) + log_p, jnp.log(wide) + log_w)
        log_g = seeding.log_density(cam, win, centre, mixed)
        r = s.image_fraction
        log_q = jnp.logaddexp(jnp.log1p(-r) + log_p, jnp.log(r) + log_g)
        return jnp.where(usable, mixed, x), jnp.where(usable, log_p - log_q, zeros)

    def _image_term(self):
        """(index, term) in the table of `Settings.image_term`, None when it is not there."""
        for i, t in enumerate(self.table.terms):
            if t.name == self.settings.image_term and self.table.reference_of[i] >= 0:
                return i, t
        return None

    # Likelihood.

    def _arm_pose(self, tracked: Float[Array, "joints 3"]) -> Float[Array, "3 3"]:
        if self.chain.root_tracked:
            return tracked
        return jnp.concatenate([self.scene.shoulder[None], tracked], axis=0)

    def _pose_for(self, arm_joint, point, current, dynamics, reach):
        """The arm pose that scores `point` as `arm_joint`: joints above it at this frame's
        estimates, joints below it (down to `reach`) carried with it by their predicted
        relative motion, on their spheres."""
        rows = list(self._arm_pose(current))
        rows[arm_joint] = point
        for child in range(arm_joint + 1, reach + 1):
            parent = ARM_PARENTS[child]
            c, p = self.chain.index(child), self.chain.index(parent)
            v = dynamics.velocity
            moved = v.previous[c] + (rows[parent] - v.previous[p]) + v.mean[c]
            rows[child] = sphere_project(moved, rows[parent], self.scene.bones[child - 1])
        return jnp.stack(rows)

    def _scores(self, which, pose, obs, state: ArmState, kind=None):
        """(T,) per-term scores of one arm pose, the views summed by the sequence's weights."""
        terms = tuple(self.table.terms[i] for i in which)
        per_view = self._view_scores(which, pose, obs, state, kind)
        return likelihood.reduce_views(terms, per_view, self._gated(which, self.scene.view_weights))

    def _gated(self, which, weights):
        """(T, V) weights of the terms `which`, from (V,) or (T, V) ones, times their gates."""
        gates = self.scene.gates[:, np.asarray(which)].T
        return jnp.broadcast_to(weights, gates.shape) * gates

    def _view_scores(self, which, pose, obs, state: ArmState, kind=None):
        """(T, V) per-term, per-view scores of one arm pose."""
        s = self.scene
        return likelihood.view_scores(
            self.settings,
            self.table,
            which,
            obs,
            s.cameras,
            state.references,
            pose,
            kind,
            s.geometry,
            state.templates,
        )

    def _fold(self, which, scores, view_weights=None) -> Scored:
        terms = tuple(self.table.terms[i] for i in which)
        weights = self.scene.view_weights if view_weights is None else view_weights
        ll, sim = likelihood.fold(terms, scores, weights, self.scene.likelihood_scale)
        return Scored(ll, sim)

    def _factor(self, j):
        """Joint j's arm joint, its factor's terms, and the lowest arm joint they reach."""
        arm_joint = self.chain.tracked[j]
        which = self.table.of_factor(arm_joint)
        return arm_joint, which, max(max(self.table.terms[i].joints) for i in which)

    def _sphere(self, arm_joint, current):
        """(centre, radius) of an arm joint's bone-length sphere at this frame (None for a
        tracked shoulder)."""
        if arm_joint == 0:
            return None
        parent = ARM_PARENTS[arm_joint]
        centre = self._arm_pose(current)[parent]
        return centre, self.scene.bones[arm_joint - 1]

    def view_weights(self, which, pose):
        """(T, V) weights of the factor's terms in every view at `pose` (`view_weighting`),
        from the sequence's view weights."""
        s, scene = self.settings, self.scene
        if s.view_weighting == "none":
            return self._gated(which, scene.view_weights)
        terms = tuple(self.table.terms[i] for i in which)
        seen = likelihood.view_visibility(
            s, terms, scene.cameras, pose, scene.geometry, scene.bones
        )
        return self._gated(which, likelihood.share_views(scene.view_weights, seen))

    def score(self, j, x, current, dynamics, obs) -> Scored:
        arm_joint, which, reach = self._factor(j)

        def per_view(point):
            pose = self._pose_for(arm_joint, point, current, dynamics, reach)
            return self._view_scores(which, pose, obs, dynamics)

        scores = jax.vmap(per_view)(x)
        centre = self._pose_for(arm_joint, jnp.mean(x, axis=0), current, dynamics, reach)
        weights = self.view_weights(which, centre)
        terms = tuple(self.table.terms[i] for i in which)
        return self._fold(which, likelihood.reduce_views(terms, scores, weights), weights)

    def soft_log_likelihood(self, j, current, dynamics, obs, weights):
        """Joint j's factor as a differentiable function of its position: soft histograms,
        bilinear sampling, the views weighted by `weights` (T, V)."""
        arm_joint, which, reach = self._factor(j)
        terms = tuple(self.table.terms[i] for i in which)

        def ll(point):
            pose = self._pose_for(arm_joint, point, current, dynamics, reach)
            per = self._view_scores(which, pose, obs, dynamics, kind="soft")
            return self._fold(which, likelihood.reduce_views(terms, per, weights), weights)[0]

        return ll

    def score_chain(self, x, dynamics, obs) -> Scored:
        which = tuple(range(len(self.table.terms)))
        one = lambda pose: self._scores(  # noqa: E731
            which, self._arm_pose(pose), obs, dynamics
        )
        if x.shape[0] <= self.settings.block_size:
            scores = jax.vmap(one)(x)
        else:  # bound the memory of N^K particles' samples and histograms
            scores = lax.map(one, x, batch_size=self.settings.block_size)
        return self._fold(which, scores)

    # Estimates.

    def estimate(self, j, log_weights, x, parent_estimate):
        s = self.settings
        if s.estimator == "mode":
            point = weighted_mode(log_weights, x, s.mode_bandwidth, s.mode_steps)
        else:
            point = weighted_mean(log_weights, x)
        arm_joint = self.chain.tracked[j]
        if arm_joint == 0 or not s.project_estimate:
            return point
        centre = self.scene.shoulder if parent_estimate is None else parent_estimate
        return sphere_project(point, centre, self.scene.bones[arm_joint - 1])

    def _soft_objective(self, j, at, current, dynamics, obs):
        """What refinement climbs: joint j's soft log-likelihood with the
        views weighted at `at`, and the joint's (centre, radius) sphere (None: the root)."""
        arm_joint, which, reach = self._factor(j)
        weights = self.view_weights(which, self._pose_for(arm_joint, at, current, dynamics, reach))
        ll = self.soft_log_likelihood(j, current, dynamics, obs, weights)
        return ll, self._sphere(arm_joint, current)

    def refine(self, j, estimate, current, dynamics, obs):
        """Gradient refinement (`refine_steps` > 0): normalised gradient ascent (optax) on
        the joint's soft-histogram log-likelihood from its estimate, back on the bone-length
        sphere after every step; the best point met (the estimate itself included) is kept,
        so the soft likelihood never falls."""
        s = self.settings
        if s.refine_steps == 0:
            return estimate
        ll, sphere = self._soft_objective(j, estimate, current, dynamics, obs)
        loss = _negated(ll)
        optimiser = optax.chain(
            optax.stateless(_unit_length),
            optax.sgd(optax.exponential_decay(s.refine_rate, 1, s.refine_decay)),
        )

        def step(_, carry):
            point, opt_state, best, best_loss = carry
            value, grad = jax.value_and_grad(loss)(point)
            better = value < best_loss
            best = jnp.where(better, point, best)
            best_loss = jnp.where(better, value, best_loss)
            grad = jnp.where(jnp.isfinite(grad), grad, 0.0)
            updates, opt_state = optimiser.update(grad, opt_state, point)
            point = optax.apply_updates(point, updates)
            if sphere is not None:
                point = sphere_project(point, *sphere)
            return point, opt_state, best, best_loss

        init = (estimate, optimiser.init(estimate), estimate, jnp.asarray(jnp.inf, estimate.dtype))
        last, _, best, best_loss = lax.fori_loop(0, s.refine_steps, step, init)
        return jnp.where(loss(last) < best_loss, last, best)


def _unit_length(updates, params=None):
    """A gradient scaled to unit length (zero stays zero): the optimiser's steps are then
    in mm, whatever the likelihood's scale."""
    del params
    norm = optax.tree.norm(updates)
    return jax.tree.map(lambda g: g / jnp.maximum(norm, 1e-12), updates)


def _negated(f):
    return lambda point: -f(point)
