"""The arm model: the seed's dynamics and the table of likelihood terms as a `ChainModel`.

Tracked joints are the shoulder, elbow and wrist with `root="tracked"`, or the elbow and wrist
with the shoulder fixed at its initial position (`root="fixed"`, the seed's eq. 13). The
model ties the parts together: the scene (`scene`), the regions and terms (`regions`,
`terms`), references that drift (`references`), views weighed by what they see (`views`),
the proposals (`proposals`) and refinement (`refine`). Every kernel is written for one
particle and `vmap`ped here, at the model's boundary.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Float, PRNGKeyArray, UInt32

from hjm_jax.arm import references as refs
from hjm_jax.arm.dynamics import VelocityState, init_velocity, update_velocity
from hjm_jax.arm.kinematics import sphere_project
from hjm_jax.arm.projection import project
from hjm_jax.arm.proposals import image_mixture, keypoint_mixture, motion_tril
from hjm_jax.arm.refine import refine
from hjm_jax.arm.scene import Scene, scoring
from hjm_jax.arm.terms import (
    Evidence,
    fold,
    keypoint_misses,
    keypoint_std_px,
    pick_person,
    reduce_views,
    template_kernel,
    untangle_swaps,
    view_scores,
)
from hjm_jax.arm.views import share_views, view_visibility
from hjm_jax.filters.base import JointContext, Prior, Scored, weighted_mean, weighted_mode
from hjm_jax.joints import ARM_PARENTS, Chain
from hjm_jax.settings import REGION_KINDS, Settings


class Observation(NamedTuple):
    """One frame as the arm model sees it: the views' packed pixels and, where the sequence
    has keypoints, every view's detections (V, people, 2 arms, 3 joints, [u, v, conf]);
    with a tracked torso, the shoulder's place on it at the previous frame and this one
    (`anchor`, (2, 3): the shoulder is then its child)."""

    frames: UInt32[Array, "views height width"]
    keypoints: Float[Array, "views people 2 3 3"] | None = None
    anchor: Float[Array, "2 3"] | None = None


def as_observation(obs) -> Observation:
    """An `Observation`, from one or from a frame's packed views alone (no keypoints)."""
    return obs if isinstance(obs, Observation) else Observation(obs)


class ArmState(NamedTuple):
    """What the arm model carries from frame to frame: the velocity model, and the reference
    histograms and templates (the scene's, drifting when `Appearance.drift` > 0)."""

    velocity: VelocityState
    references: Float[Array, "views references cells"]
    templates: Float[Array, "views references samples 4"]


class ArmModel:
    """The arm as a `ChainModel` over `chain`'s tracked joints, reading `scene`.

    Built inside the jitted programs: `settings`, `chain` and whether the sequence has
    `keypoints` are static, `scene` is traced. Observations are `Observation`s.
    """

    def __init__(self, scene: Scene, settings: Settings, chain: Chain, keypoints: bool = False):
        self.scene, self.settings, self.chain = scene, settings, chain
        self.parents = chain.parents
        self.lost_similarity = scene.lost_similarity
        self.scoring = scoring(settings, chain, keypoints, scene.cameras.R.shape[0])
        self.table = self.scoring.table
        # The table scores keypoints (the sequence has them and their terms weigh).
        self.keypoint_terms = self.table.scores_keypoints
        # One view sees little of depth: several settings act differently there.
        self.one_view = scene.references.shape[0] == 1
        dynamics = settings.dynamics
        wider = self.keypoint_terms and not self.one_view
        step = dynamics.keypoint_step_variance if wider else dynamics.step_variance
        self.step_tril = jnp.diag(jnp.sqrt(jnp.asarray(step, jnp.float32)))
        self.depth_gain = dynamics.depth_velocity_gain if self.one_view else 1.0
        self._tracked = jnp.asarray(chain.tracked, jnp.int32)

    def _arm_joint(self, j):
        """Tracked joint j's arm joint: an int for a Python j, traced for a traced one."""
        return self.chain.tracked[j] if isinstance(j, int) else self._tracked[j]

    def _switch(self, j, method, *operands):
        """`method(jj, *operands)` for joint j: called directly for a Python j; for a traced
        one (the HJM filter's loop), a `lax.switch` whose branches each compile once."""
        if isinstance(j, int):
            return method(j, *operands)

        def branch(jj, *args):
            # float32 out of every branch, whatever a term computes in between: the branches
            # must agree, also where a user has turned on JAX's 64-bit mode.
            out = method(jj, *args)
            return jax.tree.map(lambda a: a.astype(jnp.float32), out)

        branches = [partial(branch, jj) for jj in range(len(self.parents))]
        return lax.switch(j, branches, *operands)

    # The carried state.

    def init_state(self, estimates: Float[Array, "joints 3"]) -> ArmState:
        return ArmState(
            init_velocity(estimates, self.settings.dynamics.ar_history),
            self.scene.references,
            self.scene.templates,
        )

    def update_state(self, state: ArmState, estimates, lost, obs) -> ArmState:
        velocity = self._update_velocity(state.velocity, estimates, lost)
        return ArmState(
            velocity=velocity,
            references=self._drift(state.references, estimates, lost, obs),
            templates=self._drift_templates(state.templates, velocity, estimates, lost, obs),
        )

    def _drift(self, references, estimates, lost, obs):
        """The reference histograms drifting towards this frame's estimate (`drift`)."""
        appearance = self.settings.appearance
        if appearance.drift <= 0:
            return references
        s, scene = self.settings, self.scene
        now = refs.reference_histograms(
            s.regions,
            s.histogram,
            self.table,
            as_observation(obs).frames,
            scene.cameras,
            self._arm_pose(estimates),
            scene.geometry,
        )
        return refs.drift_histograms(appearance, references, now, lost)

    def _drift_templates(self, templates, velocity: VelocityState, estimates, lost, obs):
        """With one view and a tracked shoulder, templates that follow a travelling body
        (`template_drift` per template side the shoulder travels, at its predicted speed).
        Several views pin the shoulder between them, each with its own parallax, and there
        drift hurt (docs/records/2026-12-16-travelling-body-and-penalty-gate.md)."""
        appearance, regions = self.settings.appearance, self.settings.regions
        if appearance.template_drift <= 0 or not self.chain.root_tracked or not self.one_view:
            return templates
        scene = self.scene
        pose = self._arm_pose(estimates)
        now = refs.reference_templates(
            regions, self.table, as_observation(obs).frames, scene.cameras, pose, scene.geometry
        )
        speed = jnp.linalg.norm(velocity.mean[0])
        rate = jnp.minimum(1.0, appearance.template_drift * speed / self._template_side())
        std = self.settings.likelihood.template_std
        kernel = template_kernel(regions)
        return refs.drift_templates(appearance, std, kernel, templates, now, rate, lost)

    def _fades_templates(self) -> bool:
        """Whether the templates' weight follows the shoulder's travel (statically: several
        views and keypoints)."""
        return (
            self.settings.appearance.template_fade > 0
            and self.chain.root_tracked
            and not self.one_view
            and self.keypoint_terms
            and any(REGION_KINDS[t.region].compare == "template" for t in self.table.terms)
        )

    def _template_weight(self, state: ArmState) -> Float[Array, ""]:
        """With several views and keypoints, the templates' weight (`template_fade`):
        exp(-(d / (template_fade * side))^2), d the previous estimate's distance from the
        shoulder's frame-0 place and side the template's in mm at its frame-0 depth in the
        first view."""
        if not self._fades_templates():
            return jnp.ones((), jnp.float32)
        reach = self.settings.appearance.template_fade * self._template_side()
        d = jnp.linalg.norm(state.velocity.previous[0] - self.scene.shoulder)
        return jnp.exp(-jnp.square(d / reach)).astype(jnp.float32)

    def _template_side(self) -> Float[Array, ""]:
        """The shoulder template's side in mm at its frame-0 depth in the first view (at
        least 1)."""
        scene = self.scene
        side = (
            self.settings.regions.template_scale
            * scene.geometry.widths[0, 0]
            * scene.geometry.depths0[0, 0]
            / scene.cameras.K[0, 0, 0]
        )
        return jnp.maximum(side, 1.0)

    def _update_velocity(self, velocity: VelocityState, estimates, lost) -> VelocityState:
        d = self.settings.dynamics
        new = update_velocity(
            velocity,
            estimates,
            self.parents,
            model=d.velocity,
            ridge=d.ar_ridge,
            max_root=d.ar_max_root,
            max_speed=d.max_speed,
        )
        # A lost joint holds still: no velocity is predicted for it, and its lost frames'
        # motion (not observed) stays out of the history the velocity model is fitted on and
        # of its residuals.
        return new._replace(
            history=jnp.where(lost[None, :, None], velocity.history, new.history),
            mean=jnp.where(lost[:, None], 0.0, new.mean),
            surprise=jnp.where(lost[:, None, None], velocity.surprise, new.surprise),
        )

    # The proposal.

    def _relative_mean(self, state: ArmState, j: int) -> Float[Array, " 3"]:
        """Joint j's predicted velocity relative to its parent (depth damped in one view)."""
        mean = state.velocity.mean[j]
        axis = self.scene.cameras.R[0, 2]
        return mean - (1.0 - self.depth_gain) * (mean @ axis) * axis

    def predict(self, ctx: JointContext, x):
        """Eq. (8)'s drift: the joint's own relative velocity, plus its parent's motion; a
        shoulder on a tracked torso moves with its place on it."""
        mean = self._relative_mean(ctx.model_state, ctx.j)
        if ctx.parent_now is None:  # a chain root, or the elbow below a fixed shoulder
            return x + mean
        moved = x + (ctx.parent_now - ctx.parent_prev + mean)
        anchor = getattr(ctx.obs, "anchor", None)
        if anchor is None:
            return moved
        return jnp.where(self._arm_joint(ctx.j) == 0, x + (anchor[1] - anchor[0]), moved)

    def noise_tril(self, j, state: ArmState) -> Float[Array, "3 3"]:
        """Square root of joint j's proposal covariance this frame, before the recovery's
        spread (`proposals.motion_tril`)."""
        base = jnp.where(self._arm_joint(j) == 0, self.scene.root_scale, self.step_tril)
        return motion_tril(
            self.settings.proposal,
            base,
            self._relative_mean(state, j),
            state.velocity.surprise[j],
            self.scene.cameras.R[0],
            self.one_view,
        )

    def prior(self, ctx: JointContext, spread) -> Prior:
        """Joint j's motion model this frame relative to its parent (`predict` and
        `propose`'s draws before eq. (9)): its relative velocity as the mean, the narrow
        draw's covariance and, where it has one, its wide component beside it
        (`_wide_prior`)."""
        narrow = spread * self.noise_tril(ctx.j, ctx.model_state)
        mean = self._relative_mean(ctx.model_state, ctx.j)
        gain = jnp.ones((), narrow.dtype)
        share, std = self._wide_prior()
        if share <= 0:
            return Prior(gain, mean, narrow[None], jnp.zeros(1, narrow.dtype))
        wide = jnp.where(self._arm_joint(ctx.j) == 0, 0.0, share)
        trils = jnp.stack([narrow, std * jnp.eye(3, dtype=narrow.dtype)])
        fractions = jnp.stack([1.0 - wide, wide]).astype(narrow.dtype)
        return Prior(gain, mean, trils, jnp.log(fractions))

    def _wide_prior(self) -> tuple[float, float]:
        """(share, std mm per axis) of the elbow's and wrist's motion prior that is wide:
        with several views the wide draws' (`wide_fraction`, `wide_std`); with one view and
        keypoint draws the undrawn tail's (`keypoint_tail`, `keypoint_tail_std`)."""
        p = self.settings.proposal
        if not self.one_view:
            return p.wide_fraction, p.wide_std
        if self.keypoint_terms and p.keypoint_fraction > 0:
            return p.keypoint_tail, p.keypoint_tail_std
        return 0.0, 0.0

    def anchors(self):
        """A tracked shoulder is free (centre 0); an elbow below a fixed shoulder lies on
        its sphere about it; every other joint on its bone's sphere about its parent."""
        centres, radii = [], []
        for arm_joint, parent in zip(self.chain.tracked, self.parents, strict=True):
            below_fixed = parent < 0 and arm_joint > 0
            centres.append(self.scene.shoulder if below_fixed else jnp.zeros(3))
            radii.append(0.0 if arm_joint == 0 else self.scene.bones[arm_joint - 1])
        return jnp.stack(centres).astype(jnp.float32), jnp.stack(radii).astype(jnp.float32)

    def perturb(self, key: PRNGKeyArray, ctx: JointContext, x, spread):
        """Eq. (8)'s noise, then eq. (9): back onto the bone-length sphere (not the root)."""
        z = jax.random.normal(key, x.shape, x.dtype)
        return self._moved(ctx, x, z, spread)

    def _moved(self, ctx: JointContext, x, z, spread):
        """`perturb` given its standard normal draws `z`."""
        x = x + z @ (spread * self.noise_tril(ctx.j, ctx.model_state)).T
        return self._onto_sphere(ctx, x)

    def _onto_sphere(self, ctx: JointContext, x):
        """Eq. (9): points back onto joint j's bone-length sphere (a tracked root: as they are)."""
        arm_joint = self._arm_joint(ctx.j)
        if isinstance(arm_joint, int) and arm_joint == 0:
            return x
        centre = jnp.broadcast_to(self.scene.shoulder, x.shape)  # below a fixed shoulder
        if ctx.parent_now is not None:
            centre = jnp.where(ctx.root, centre, ctx.parent_now)
        radius = self.scene.bones[jnp.maximum(arm_joint - 1, 0)]
        projected = jax.vmap(sphere_project, in_axes=(0, 0, None))(x, centre, radius)
        return jnp.where(arm_joint == 0, x, projected)

    def propose(self, key: PRNGKeyArray, ctx: JointContext, means, spread):
        """The first layer's draw: `perturb` for most particles; with several views a share
        `wide_fraction` of an arm joint's drawn `wide_std` mm per axis around the prediction
        instead; and, for the joint of `image_term`, a share `image_fraction` drawn from the
        image, with every particle's log(prior / proposal) under the mixture. A particle is
        narrow or wide, never both, so one standard normal draw serves either."""
        p = self.settings.proposal
        z = jax.random.normal(key, means.shape, means.dtype)
        x = self._moved(ctx, means, z, spread)
        zeros = jnp.zeros(x.shape[0], x.dtype)
        arm_joint = self._arm_joint(ctx.j)
        if isinstance(arm_joint, int) and arm_joint == 0:
            return x, zeros
        wide = 0.0 if self.one_view else p.wide_fraction
        if wide > 0:
            far = self._onto_sphere(ctx, means + p.wide_std * z)
            pick = jax.random.uniform(jax.random.fold_in(key, 2), (x.shape[0],), x.dtype)
            x = jnp.where(((pick < wide) & (arm_joint != 0))[:, None], far, x)
        if self._keypoint_draws(ctx):
            return self._from_keypoints(key, ctx, x, means, spread, wide)
        image = self._image_term()
        num = int(round(p.image_fraction * x.shape[0]))
        if image is None or num == 0 or max(image[1].joints) not in self.chain.tracked:
            return x, zeros
        index, term = image
        target = max(term.joints)

        def drawn(x):
            camera = jax.tree.map(lambda a: a[0], self.scene.cameras)
            reference = ctx.model_state.references[0, self.table.reference_of[index]]
            tril = spread * self.noise_tril(ctx.j, ctx.model_state)
            return image_mixture(
                key,
                p,
                self.settings.histogram.bins,
                camera,
                as_observation(ctx.obs).frames[0],
                reference,
                self._sphere(target, ctx.current),
                x,
                means,
                tril,
                wide,
            )

        if isinstance(arm_joint, int):
            return drawn(x) if arm_joint == target else (x, zeros)
        return lax.cond(arm_joint == target, drawn, lambda x: (x, zeros), x)

    def _keypoint_draws(self, ctx: JointContext) -> bool:
        """Whether a share of this frame's particles is drawn from keypoints (statically:
        the sequence has them, the table scores them, `keypoint_fraction` > 0)."""
        return (
            getattr(ctx.obs, "keypoints", None) is not None
            and self.settings.proposal.keypoint_fraction > 0
            and self.keypoint_terms
        )

    def _from_keypoints(self, key, ctx: JointContext, x, means, spread, wide):
        """`proposals.keypoint_mixture` in the view most confident of the joint's detection
        (a tracked shoulder has no sphere: its particles are left as drawn). Of this arm's
        detection and the other arm's, the one nearer the prediction is drawn from: through
        a left/right swap the draws stay on this arm."""
        scene, arm_joint = self.scene, self._arm_joint(ctx.j)
        detections = self._detections(ctx.obs.keypoints, ctx.model_state)  # (V, 2, 3, 3)
        own = detections[:, 0, arm_joint]  # (V, 3)
        v = jnp.argmax(own[:, 2])
        camera = jax.tree.map(lambda a: a[v], scene.cameras)
        predicted, _ = project(camera, jnp.mean(means, axis=0))
        other = detections[v, 1, arm_joint]
        nearer = jnp.sum((other[:2] - predicted) ** 2) < jnp.sum((own[v, :2] - predicted) ** 2)
        swapped = (other[2] > 0) & nearer
        own = own.at[v, :2].set(jnp.where(swapped, other[:2], own[v, :2]))
        std = keypoint_std_px(self.settings.likelihood, scene.cameras, scene.geometry, arm_joint)
        tril = spread * self.noise_tril(ctx.j, ctx.model_state)
        p = self.settings.proposal

        def on_sphere(_):
            sphere = self._sphere(arm_joint, ctx.current)
            tail = self._wide_prior() if self.one_view else (0.0, 0.0)
            return keypoint_mixture(
                key, p, camera, own[v], std[v], sphere, x, means, tril, wide, tail
            )

        def as_drawn(_):
            return x, jnp.zeros(x.shape[0], x.dtype)

        if isinstance(arm_joint, int):
            return as_drawn(None) if arm_joint == 0 else on_sphere(None)
        return lax.cond(arm_joint == 0, as_drawn, on_sphere, None)

    def _image_term(self):
        """(index, term) in the table of `Proposal.image_term`, None when it is not there."""
        for i, t in enumerate(self.table.terms):
            if t.name == self.settings.proposal.image_term:
                return i, t
        return None

    # The likelihood.

    def _arm_pose(self, tracked: Float[Array, "joints 3"]) -> Float[Array, "3 3"]:
        if self.chain.root_tracked:
            return tracked
        return jnp.concatenate([self.scene.shoulder[None], tracked], axis=0)

    def _pose_for(self, arm_joint, point, current, state: ArmState, reach):
        """The arm pose that scores `point` as `arm_joint`: joints above it at this frame's
        estimates, joints below it (down to `reach`) carried with it by their predicted
        relative motion, on their spheres."""
        rows = list(self._arm_pose(current))
        rows[arm_joint] = point
        for child in range(arm_joint + 1, reach + 1):
            parent = ARM_PARENTS[child]
            c, p = self.chain.index(child), self.chain.index(parent)
            v = state.velocity
            moved = v.previous[c] + (rows[parent] - v.previous[p]) + v.mean[c]
            rows[child] = sphere_project(moved, rows[parent], self.scene.bones[child - 1])
        return jnp.stack(rows)

    def _evidence(self, obs, state: ArmState) -> Evidence:
        scene, obs = self.scene, as_observation(obs)
        keypoints = None
        if obs.keypoints is not None:
            keypoints = self._detections(obs.keypoints, state)
        return Evidence(
            obs.frames,
            scene.cameras,
            state.references,
            state.templates,
            scene.geometry,
            keypoints,
            scene.plates,
            scene.plate_ok,
        )

    def observe(self, state: ArmState, obs):
        """The frame with its detections read once for every joint (`_detections`)."""
        if not isinstance(obs, Observation) or obs.keypoints is None:
            return obs
        return obs._replace(keypoints=self._detections(obs.keypoints, state))

    def _detections(self, keypoints, state: ArmState):
        """In each view, the person nearest the previous frame's estimate (`pick_person`),
        their arms relabelled where the views agree on a swap (`untangle_swaps`): (V, 2, 3,
        3) from a frame's (V, people, 2, 3, 3); as they are once `observe`d."""
        if keypoints.ndim == 4:
            return keypoints
        scene = self.scene
        previous = self._arm_pose(state.velocity.previous)
        picked = pick_person(scene.cameras, previous, keypoints)
        if not self.settings.likelihood.keypoint_untangle:
            return picked
        return untangle_swaps(self.settings.likelihood, scene.cameras, scene.geometry, picked)

    def _terms(self, which) -> tuple:
        return tuple(self.table.terms[i] for i in which)

    def _scores(self, which, pose, obs, state: ArmState, kind=None):
        """(T,) per-term scores of one arm pose, the views summed by the sequence's weights."""
        per_view = self._view_scores(which, pose, obs, state, kind)
        weights = self._gated(which, self.scene.view_weights, state)
        return reduce_views(self._terms(which), per_view, weights)

    def _gated(self, which, weights, state: ArmState):
        """(T, V) weights of the terms `which`, from (V,) or (T, V) ones, times their gates
        and, for templates, their weight at `state` (`_template_weight`)."""
        gates = self.scene.gates[:, np.asarray(which)].T
        if self._fades_templates():
            fades = np.asarray(
                [REGION_KINDS[self.table.terms[i].region].compare == "template" for i in which]
            )
            gates = gates * jnp.where(fades[:, None], self._template_weight(state), 1.0)
        return jnp.broadcast_to(weights, gates.shape) * gates

    def _view_scores(self, which, pose, obs, state: ArmState, kind=None):
        """(T, V) per-term, per-view scores of one arm pose."""
        return view_scores(self.scoring, which, self._evidence(obs, state), pose, kind)

    def _fold(self, which, scores, view_weights=None) -> Scored:
        weights = self.scene.view_weights if view_weights is None else view_weights
        ll, sim = fold(self._terms(which), scores, weights, self.scene.likelihood_scale)
        return Scored(ll, sim)

    def _factor(self, j):
        """Joint j's arm joint, its factor's terms, and the lowest arm joint they reach."""
        arm_joint = self.chain.tracked[j]
        which = self.table.of_factor(arm_joint)
        return arm_joint, which, max(max(self.table.terms[i].joints) for i in which)

    def _sphere(self, arm_joint, current):
        """(centre, radius) of an arm joint's bone-length sphere at this frame: None for a
        Python 0 (a shoulder has none); for a traced arm joint, the shoulder's entry is
        the upper arm's sphere, to be masked by the caller."""
        if isinstance(arm_joint, int):
            if arm_joint == 0:
                return None
            return self._arm_pose(current)[ARM_PARENTS[arm_joint]], self.scene.bones[arm_joint - 1]
        parent = jnp.maximum(arm_joint - 1, 0)  # the chain's parent, ARM_PARENTS
        return self._arm_pose(current)[parent], self.scene.bones[parent]

    def view_weights(self, which, pose, state: ArmState):
        """(T, V) weights of the factor's terms in every view at `pose` (`view_weighting`),
        from the sequence's view weights."""
        scene = self.scene
        if self.settings.likelihood.view_weighting == "none" or self.one_view:
            # as `share_views` gives one view
            return self._gated(which, scene.view_weights, state)
        seen = view_visibility(
            self.settings.regions,
            self._terms(which),
            scene.cameras,
            pose,
            scene.geometry,
            scene.bones,
        )
        return self._gated(which, share_views(scene.view_weights, seen), state)

    def score(self, ctx: JointContext, x) -> Scored:
        """Joint j's factor: its terms differ from joint to joint, so a traced j branches.
        The evidence (with the person picked among the detections) does not depend on the
        joint, so it is gathered outside the branches: the program holds it once."""
        evidence = self._evidence(ctx.obs, ctx.model_state)
        return self._switch(ctx.j, self._score_at, ctx, x, evidence)

    def _score_at(self, j: int, ctx: JointContext, x, evidence: Evidence) -> Scored:
        arm_joint, which, reach = self._factor(j)
        current, state, terms = ctx.current, ctx.model_state, self._terms(which)

        def per_view(point):
            pose = self._pose_for(arm_joint, point, current, state, reach)
            return view_scores(self.scoring, which, evidence, pose)

        scores = jax.vmap(per_view)(x)
        centre = self._pose_for(arm_joint, jnp.mean(x, axis=0), current, state, reach)
        weights = self.view_weights(which, centre, state)
        scored = self._fold(which, reduce_views(terms, scores, weights), weights)
        anchor = getattr(ctx.obs, "anchor", None)
        if arm_joint == 0 and anchor is not None:  # held near its place on the torso
            shrug = self.settings.torso.shrug_std
            d2 = jnp.sum((x - anchor[1]) ** 2, -1)
            scored = scored._replace(log_likelihood=scored.log_likelihood - 0.5 * d2 / shrug**2)
        keypoints = evidence.keypoints
        density = [(n, t) for n, t in enumerate(terms) if t.kind == "density"]
        if keypoints is None or not density:
            return scored
        # A joint its keypoints see is not lost for what the images say: its likelihood is
        # trusted (`filters.base.trusted_weights`) and the proposal keeps its spread. It is
        # lost where the particle misses every confident detection of it (a similarity below
        # the threshold): the track has left them, and its search widens until it finds them.
        confidence = keypoints[:, 0, arm_joint, 2]
        floor = jnp.where(jnp.any(confidence > 0), self.lost_similarity, -jnp.inf)
        similarity = jnp.maximum(scored.similarity, floor)
        lk = self.settings.likelihood
        misses = [
            keypoint_misses(lk, scores[:, n], keypoints[:, 0, t.joints[0], 2]) for n, t in density
        ]
        missed = jnp.all(jnp.stack(misses), axis=0)
        # Just below the threshold: flagged lost, the diagnostic still a similarity.
        below = jnp.minimum(scored.similarity, jnp.nextafter(self.lost_similarity, -jnp.inf))
        return scored._replace(similarity=jnp.where(missed, below, similarity))

    def soft_log_likelihood(self, ctx: JointContext, weights, evidence: Evidence | None = None):
        """Joint j's factor as a differentiable function of its position: soft histograms,
        bilinear sampling, the views weighted by `weights` (T, V); `evidence` the frame's
        (`_evidence`, gathered here if not given)."""
        arm_joint, which, reach = self._factor(ctx.j)
        terms = self._terms(which)
        if evidence is None:
            evidence = self._evidence(ctx.obs, ctx.model_state)

        def ll(point):
            pose = self._pose_for(arm_joint, point, ctx.current, ctx.model_state, reach)
            per = view_scores(self.scoring, which, evidence, pose, kind="soft")
            return self._fold(which, reduce_views(terms, per, weights), weights)[0]

        return ll

    def score_chain(self, x, state: ArmState, obs) -> Scored:
        which = tuple(range(len(self.table.terms)))

        def one(pose):
            return self._scores(which, self._arm_pose(pose), obs, state)

        block = self.settings.block_size
        if x.shape[0] <= block:
            scores = jax.vmap(one)(x)
        else:  # bound the memory of N^K particles' samples and histograms
            scores = lax.map(one, x, batch_size=block)
        return self._fold(which, scores, self._gated(which, self.scene.view_weights, state))

    # The estimate.

    def estimate(self, ctx: JointContext, log_weights, x):
        e = self.settings.estimator
        if e.kind == "mode":
            point = weighted_mode(log_weights, x, e.bandwidth, e.steps)
        else:
            point = weighted_mean(log_weights, x)
        arm_joint = self._arm_joint(ctx.j)
        if not e.onto_sphere or (isinstance(arm_joint, int) and arm_joint == 0):
            return point
        on = sphere_project(point, *self._sphere(arm_joint, ctx.current))
        return jnp.where(arm_joint == 0, point, on)

    def refine(self, ctx: JointContext, estimate):
        """Gradient refinement (`Refinement.steps` > 0) of the joint's estimate on its soft
        likelihood, the views weighted at the estimate (`refine.refine`)."""
        if self.settings.refinement.steps == 0:
            return estimate, jnp.zeros((), estimate.dtype)
        evidence = self._evidence(ctx.obs, ctx.model_state)  # as `score`: once, not per branch
        return self._switch(ctx.j, self._refine_at, ctx, estimate, evidence)

    def _refine_at(self, j: int, ctx: JointContext, estimate, evidence: Evidence):
        ctx = ctx._replace(j=j)
        arm_joint, which, reach = self._factor(j)
        at = self._pose_for(arm_joint, estimate, ctx.current, ctx.model_state, reach)
        weights = self.view_weights(which, at, ctx.model_state)
        ll = self.soft_log_likelihood(ctx, weights, evidence)
        return refine(self.settings.refinement, ll, estimate, self._sphere(arm_joint, ctx.current))
