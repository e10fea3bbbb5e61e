"""The likelihood as a table of terms: folds against term-by-term references, a toy term and a
penalty added without touching the filters, traced settings that share one program, and the
layers the core may import."""

import functools
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import count_compiles, flexion_past_range, rendered_sequence

import hjm_jax as hjm
from hjm_jax.arm import appearance, references, regions, terms
from hjm_jax.arm.model import ArmModel
from hjm_jax.arm.projection import stack
from hjm_jax.arm.scene import make_scene
from hjm_jax.filters.base import JointContext
from hjm_jax.joints import chain
from hjm_jax.settings import ELBOW, SHOULDER, TERMS, WRIST, Term

# A toy term the filters know nothing about: a patch at the elbow, in the elbow's factor.
ELBOW_PATCH = Term("elbow_patch", "patch", (ELBOW,), factors=(ELBOW,), weight=0.5)
# A toy penalty: the forearm rectangle against the upper arm's reference.
FOREARM_UNLIKE_UPPER = Term(
    "unlike_upper",
    "limb",
    (ELBOW, WRIST),
    factors=(WRIST,),
    weight=0.3,
    kind="penalty",
    reference="upper_arm",
)


@pytest.fixture(scope="module")
def frames_and_pose():
    frames, cam, truth = rendered_sequence(3, seed=4)
    return appearance.pack_rgb(jnp.asarray(frames)), stack([cam]), truth


def _model(settings, frames, cams, pose, root="tracked"):
    ch = chain(root)
    pose = jnp.asarray(pose, jnp.float32)
    # compiled: dispatched op by op, building the scene and scoring took a minute and a half
    build = jax.jit(make_scene, static_argnums=(0, 1))
    scene = build(settings, ch, frames[0][None], cams, pose, jnp.ones(1), settings.traced())
    return ArmModel(scene, settings, ch)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _term_score(st, table, obs, cams, pose, frame0, pose0, geometry):
    refs = references.reference_histograms(
        st.regions, st.histogram, table, frame0, cams, pose0, geometry
    )
    templates = references.reference_templates(st.regions, table, frame0, cams, pose0, geometry)
    scoring = terms.Scoring(st.regions, st.histogram, st.likelihood, table)
    evidence = terms.Evidence(obs, cams, refs, templates, geometry)
    return terms.term_scores(scoring, (0,), evidence, pose, jnp.ones(1))[0]


def _one_term(model, term, pose, obs, frame0, pose0):
    """One term's score at one pose, through a table holding that term alone (reference;
    compiled once per term, as op-by-op dispatch of the template's samples took minutes)."""
    by_name = {t.name: t for t in model.settings.likelihood.terms}
    ref = by_name[term.reference] if term.reference else term
    table = terms.Table((term,), (ref,), (0,))
    cams, geometry = model.scene.cameras, model.scene.geometry
    return float(_term_score(model.settings, table, obs, cams, pose, frame0, pose0, geometry))


def _folded(terms, scores, gates):
    """-scale (sum_sim w (1 - s) + sum_pen w g s), from each term's own score and gate."""
    return -20.0 * sum(
        t.weight
        * ((1 - scores[t.name]) if t.kind == "similarity" else gates[t.name] * scores[t.name])
        for t in terms
    )


@pytest.mark.parametrize("root", ["tracked", "fixed"])
def test_factors_and_chain_fold_the_table_term_by_term(frames_and_pose, root):
    """Each factor's log-likelihood is -scale (sum_sim w (1 - s) + sum_pen w g s) over exactly
    the terms listing its joint, each term scored on its own (the reference); the chain's is
    the same over every term with a tracked factor."""
    frames, cams, truth = frames_and_pose
    settings = hjm.Settings(
        terms=(*hjm.Settings().likelihood.terms, ELBOW_PATCH, FOREARM_UNLIKE_UPPER)
    )
    settings = settings.validate()
    model = _model(settings, frames, cams, truth[0], root)
    frame0, pose0 = frames[0][None], jnp.asarray(truth[0], jnp.float32)
    obs = frames[2][None]
    rng = np.random.default_rng(0)
    poses = truth[2][None] + rng.normal(0, 25, (3, 3, 3))
    # On the bone-length spheres, as the factors put a joint's carried descendants.
    bones = np.linalg.norm(np.diff(truth[0], axis=0), axis=-1)
    for j in (ELBOW, WRIST):
        d = poses[:, j] - poses[:, j - 1]
        poses[:, j] = poses[:, j - 1] + d * (bones[j - 1] / np.linalg.norm(d, axis=-1))[:, None]
    tracked = jnp.asarray(poses[:, list(model.chain.tracked)], jnp.float32)
    chain_scored = jax.jit(model.score_chain)(tracked, model.init_state(tracked[0]), obs)
    active = [
        t
        for t in settings.likelihood.terms
        if set(t.factors) & set(model.chain.tracked) and t.region != "keypoint"  # none here
    ]
    assert [t.name for t in model.table.terms] == [t.name for t in active]
    for p in range(3):
        pose = poses[p].copy()
        if root == "fixed":
            pose[0] = truth[0][0]
        pose = jnp.asarray(pose, jnp.float32)
        scores = {t.name: _one_term(model, t, pose, obs, frame0, pose0) for t in active}
        # A penalty counts as far as its gate says (tested on its own below).
        gates = {t.name: float(model.scene.gates[0, i]) for i, t in enumerate(active)}
        want = _folded(active, scores, gates)
        assert float(chain_scored.log_likelihood[p]) == pytest.approx(want, abs=1e-4)
        # The elbow's factor, scored with the shoulder where the pose has it.
        j = model.chain.index(ELBOW)
        current = pose[np.asarray(model.chain.tracked)]
        dyn = model.init_state(current)
        ctx = JointContext(j, current, None, None, dyn, obs)
        got = jax.jit(lambda x, ctx=ctx: model.score(ctx, x))(pose[ELBOW][None])
        mine = [t for t in active if ELBOW in t.factors]
        assert any(t.kind == "penalty" for t in mine)  # the penalty beyond the elbow
        assert float(got.log_likelihood[0]) == pytest.approx(_folded(mine, scores, gates), abs=1e-4)
        # The reported similarity: the similarity terms' weighted mean (penalties not in it).
        mine = [t for t in mine if t.kind == "similarity"]
        sim = sum(t.weight * scores[t.name] for t in mine) / sum(t.weight for t in mine)
        assert float(got.similarity[0]) == pytest.approx(sim, abs=1e-6)


def test_a_toy_term_changes_the_track_without_touching_the_filters(frames_and_pose):
    frames, cam, truth = rendered_sequence(12, seed=2)
    seq = hjm.Sequence.from_arrays(frames, cam, truth[0], truth)
    plain = hjm.track(seq, particles=30, root="fixed")
    settings = hjm.Settings(terms=(*hjm.Settings().likelihood.terms, ELBOW_PATCH))
    toy = hjm.track(seq, particles=30, root="fixed", settings=settings)
    assert np.all(np.isfinite(toy.joints)) and not np.array_equal(plain.joints, toy.joints)


def test_bad_terms_are_refused_by_name():
    for term, says in [
        (Term("x", "blob", (WRIST,), (WRIST,)), "unknown region 'blob'"),
        (Term("x", "flexion", (0, 1, 2), (WRIST,)), "a prior"),
        (Term("x", "flexion", (0, 1, 2), (WRIST,), kind="penalty", reference="forearm"), "prior"),
        (Term("x", "limb", (ELBOW, WRIST), (WRIST,), reference="flexion"), "no image region"),
        (Term("x", "limb", (WRIST,), (WRIST,)), "takes 2 joints"),
        (Term("x", "patch", (WRIST,), (WRIST,), kind="bonus"), "kind must be"),
        (Term("x", "patch", (WRIST,), (WRIST,), reference="nothing"), "is no term"),
        (Term("forearm", "patch", (WRIST,), (WRIST,)), "unique"),
    ]:
        with pytest.raises(hjm.InputError, match=says):
            hjm.Settings(terms=(*hjm.Settings().likelihood.terms, term)).validate()


def test_a_tracked_joint_without_a_term_is_refused():
    frames, cam, truth = rendered_sequence(3, seed=3)
    seq = hjm.Sequence.from_arrays(frames, cam, truth[0], truth)
    no_patch = tuple(
        t
        for t in hjm.Settings().likelihood.terms
        if t.name not in ("shoulder_template", "shoulder_keypoint")
    )
    no_patch = tuple(
        t._replace(factors=tuple(f for f in t.factors if f != SHOULDER)) for t in no_patch
    )
    assert all(t.factors for t in no_patch)  # every term still scores some joint
    with pytest.raises(hjm.InputError, match="no term scores the shoulder"):
        hjm.track(seq, particles=5, settings=hjm.Settings(terms=no_patch))
    # With the shoulder fixed it needs no term of its own, and the arm is tracked.
    track = hjm.track(seq, particles=5, root="fixed", settings=hjm.Settings(terms=no_patch))
    assert track.joints.shape == truth.shape and np.all(np.isfinite(track.joints))
    np.testing.assert_array_equal(track.joints[:, 0], np.broadcast_to(seq.init[0], (3, 3)))
    assert np.abs(track.joints[1:, 1:] - track.joints[0, 1:]).max() > 0


def test_traced_settings_and_view_weights_share_one_program():
    """Sequences that differ only in traced settings (likelihood scale, lost threshold) or
    view weights run the same compiled program, and each number, changed alone, is
    honoured: a sharper likelihood (scale 60 for 20) or a view counted twice concentrates
    the weights (a lower mean ESS), half a view's weight spreads them (a higher one), a
    threshold above every similarity flags frames lost that were not."""
    frames, cam, truth = rendered_sequence(10, seed=3)
    seq = hjm.Sequence.from_arrays(frames, cam, truth[0], truth)
    first = hjm.track(seq, particles=20, root="fixed")
    ess = first.info["ess"][1:].mean()
    assert not first.info["lost"].any()
    with count_compiles() as n:
        sharp = hjm.Settings(likelihood_scale=60.0)
        sharper = hjm.track(seq, particles=20, root="fixed", settings=sharp)
        strict = hjm.Settings(lost_similarity=1.01)  # above any similarity
        lost = hjm.track(seq, particles=20, root="fixed", settings=strict)
        weighted = {}
        for w in (0.5, 2.0):
            seq.view_weights = np.array([w])
            weighted[w] = hjm.track(seq, particles=20, root="fixed")
        seq.view_weights = np.array([1.0])
        again = hjm.track(seq, particles=20, root="fixed")
    assert n[0] == 0
    np.testing.assert_array_equal(first.joints, again.joints)
    for other in (sharper, weighted[0.5], weighted[2.0]):
        assert not np.array_equal(first.joints, other.joints)
    assert sharper.info["ess"][1:].mean() < ess and weighted[2.0].info["ess"][1:].mean() < ess
    assert weighted[0.5].info["ess"][1:].mean() > ess
    assert lost.info["lost"][1:].all()


def test_lost_threshold_is_read_from_the_scene():
    """lost_similarity 1.01 flags every frame lost; 0 flags none."""
    frames, cam, truth = rendered_sequence(6, seed=3)
    seq = hjm.Sequence.from_arrays(frames, cam, truth[0], truth)
    everything = hjm.track(
        seq, particles=10, root="fixed", settings=hjm.Settings(lost_similarity=1.01)
    )
    nothing = hjm.track(seq, particles=10, root="fixed", settings=hjm.Settings(lost_similarity=0.0))
    assert everything.info["lost"][1:].all() and not nothing.info["lost"].any()
    sim = nothing.info["similarity"]
    assert np.all((sim > 0) & (sim <= 1 + 1e-6))


def test_core_layers_import_neither_opencv_nor_files_nor_the_application():
    code = (
        "import sys\n"
        "import hjm_jax.filters.hjm, hjm_jax.filters.naive, hjm_jax.arm.model\n"
        "import hjm_jax.tracking.programs\n"
        "bad = [m for m in sys.modules if m == 'cv2' or m.startswith(('hjm_jax.app',\n"
        "       'hjm_jax.data.files', 'hjm_jax.data.sequence', 'hjm_jax.data.opencv',\n"
        "       'hjm_jax.scenes'))]\n"
        "print(bad)\n"
        "sys.exit(1 if bad else 0)\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr


def test_shoulder_factor_scores_the_upper_arm_to_the_carried_elbow(frames_and_pose):
    """The shoulder's factor reaches below its joint: the upper arm is scored to the elbow
    moved with the shoulder hypothesis (and its predicted relative motion), on its sphere."""
    frames, cams, truth = frames_and_pose
    settings = hjm.Settings().validate()
    model = _model(settings, frames, cams, truth[0])
    frame0, pose0 = frames[0][None], jnp.asarray(truth[0], jnp.float32)
    obs = frames[1][None]
    current = jnp.asarray(truth[0], jnp.float32)
    dyn = model.init_state(current)
    velocity = dyn.velocity
    velocity = velocity._replace(mean=velocity.mean.at[1].set(jnp.array([5.0, 0.0, -3.0])))
    dyn = dyn._replace(velocity=velocity)
    shoulder = current[SHOULDER] + jnp.array([12.0, -4.0, 6.0])
    ctx = JointContext(0, current, None, None, dyn, obs)
    got = jax.jit(lambda x: model.score(ctx, x))(shoulder[None])
    elbow = current[ELBOW] + (shoulder - current[SHOULDER]) + velocity.mean[1]
    bone = jnp.linalg.norm(current[ELBOW] - current[SHOULDER])
    elbow = shoulder + (elbow - shoulder) * bone / jnp.linalg.norm(elbow - shoulder)
    pose = current.at[SHOULDER].set(shoulder).at[ELBOW].set(elbow)
    terms = {t.name: t for t in settings.likelihood.terms}
    s_template = _one_term(model, terms["shoulder_template"], pose, obs, frame0, pose0)
    s_upper = _one_term(model, terms["upper_arm"], pose, obs, frame0, pose0)
    edges = terms["upper_arm_edges"]  # the upper arm's outline, to the same carried elbow
    s_edges = _one_term(model, edges, pose, obs, frame0, pose0)
    want = -20.0 * ((1 - s_template) + (1 - s_upper) + edges.weight * (1 - s_edges))
    assert float(got.log_likelihood[0]) == pytest.approx(want, abs=1e-4)


def test_appearance_drift_blends_references_only_where_they_still_match(frames_and_pose):
    """With drift a, a reference becomes (1 - a) ref + a hist(estimate's region) where the
    two match at least `drift_gate`, and stays where they do not or a joint is lost."""
    frames, cams, truth = frames_and_pose
    obs = frames[2][None]
    pose = jnp.asarray(truth[2], jnp.float32)
    for gate, lost, moves in [(0.0, False, True), (1.0, False, False), (0.0, True, False)]:
        settings = hjm.Settings(drift=0.25, drift_gate=gate).validate()
        model = _model(settings, frames, cams, truth[0])
        state = model.init_state(pose)
        lost_flags = jnp.array([lost, False, False])
        new = jax.jit(model.update_state)(state, pose, lost_flags, obs).references
        now = jax.jit(references.reference_histograms, static_argnums=(0, 1, 2))(
            settings.regions, settings.histogram, model.table, obs, cams, pose, model.scene.geometry
        )
        want = 0.75 * state.references + 0.25 * now if moves else state.references
        np.testing.assert_allclose(np.asarray(new), np.asarray(want), atol=1e-6)
    assert not np.allclose(np.asarray(now), np.asarray(state.references))  # it can move


def test_templates_follow_a_travelling_body_only(frames_and_pose):
    """With template drift g the templates become t + r (now - t), r = min(1, g |v| / side)
    with v the shoulder's predicted velocity and side the template's side in mm (frame-0
    width x depth / focal length), where both frames see the sample, the template still
    matches and nothing is lost; a body that stands still keeps frame 0's template."""
    frames, cams, truth = frames_and_pose
    obs = frames[2][None]
    pose = jnp.asarray(truth[2], jnp.float32)
    cases = [  # speed mm/frame, gate, lost, expected rate (None: from the formula)
        (0.0, 0.0, False, 0.0),
        (12.0, 0.0, False, None),
        (1e4, 0.0, False, 1.0),
        (12.0, 1.0, False, 0.0),
        (12.0, 0.0, True, 0.0),
    ]
    for speed, gate, lost, rate in cases:
        settings = hjm.Settings(template_drift=3.0, template_gate=gate).validate()
        model = _model(settings, frames, cams, truth[0])
        state = model.init_state(pose)
        velocity = state.velocity._replace(
            mean=state.velocity.mean.at[0].set(jnp.array([speed, 0.0, 0.0], jnp.float32))
        )
        # `update_state` refits the velocity; the drift reads the refitted one, so call
        # the drift with a velocity given here.
        new = jax.jit(model._drift_templates)(
            state.templates, velocity, pose, jnp.array([lost, False, False]), obs
        )
        now = np.asarray(
            jax.jit(references.reference_templates, static_argnums=(0, 1))(
                settings.regions, model.table, obs, cams, pose, model.scene.geometry
            )
        )
        old = np.asarray(state.templates)
        if rate is None:
            g = model.scene.geometry
            side = settings.regions.template_scale * float(g.widths[0, 0]) * float(g.depths0[0, 0])
            side = side / float(cams.K[0, 0, 0])
            rate = min(1.0, 3.0 * speed / side)
            assert 0.05 < rate < 1.0, rate  # the case exercises the formula, not the clip
        seen = (now[..., 3] * old[..., 3])[..., None]
        want = old.copy()
        want[..., :3] = old[..., :3] + rate * seen * (now[..., :3] - old[..., :3])
        np.testing.assert_allclose(np.asarray(new), want, atol=1e-4)
    assert np.abs(now[..., :3] - old[..., :3]).max() > 10  # the template can move


@pytest.fixture(scope="module")
def realistic(tmp_path_factory):
    """Three frames of a realistic render (plain clothing, a photograph behind, 3-5 m away)
    whose hand looks partly like its forearm (measured gate 0.75)."""
    from hjm_jax.scenes.motions import built_in
    from hjm_jax.scenes.synth import synthesise

    out = tmp_path_factory.mktemp("realistic") / "jab"
    synthesise(
        built_in("jab", 3, 60.0, 0),
        out,
        views=1,
        seed=1000,
        background="photo",
        distance=(3000.0, 5000.0),
        clothing="plain",
    )
    seq = hjm.load_sequence(out)
    frames = np.stack([f[0] for f in seq.iter_frames()])
    return appearance.pack_rgb(jnp.asarray(frames)), stack(seq.cameras), seq.truth


def _similarity_by_hand(model, i, frame, cams, pose):
    """Term i's region at `pose` (one view, frame 0's limb widths) sampled and histogrammed
    outside the model's scoring, against the term's frame-0 reference."""
    settings, t = model.settings, model.table.terms[i]
    uv, _ = regions.project_pose(cams, pose)
    width = model.scene.geometry.widths[0, regions.limb_of(t)]
    sample = regions.SAMPLERS[t.region]
    xs, ys, ws = sample(settings.regions, uv[0, np.asarray(t.joints)], width)
    hist = appearance.region_histograms(
        frame,
        regions.view_sizes(cams),
        jnp.zeros(1, jnp.int32),
        xs[None],
        ys[None],
        ws[None],
        bins=settings.histogram.bins,
        interpolation=settings.histogram.interpolation,
    )
    reference = model.scene.references[0, model.table.reference_of[i]]
    return float(appearance.bhattacharyya(hist[0], reference))


def test_a_penalty_counts_as_far_as_it_does_not_fire_at_the_given_pose(realistic):
    """The gate of a penalty against an image reference is 1 - its score at frame 0's pose
    (clipped to [0, 1]), every other term's 1, and the wrist's log-likelihood is
    -scale (sum_sim w (1 - s) + sum_pen w g s); without `penalty_gate` every gate is 1."""
    frames, cams, truth = realistic
    frame0, pose0 = frames[0][None], jnp.asarray(truth[0], jnp.float32)
    settings = hjm.Settings(view_weighting="none").validate()
    model = _model(settings, frames, cams, truth[0])
    table = model.table
    beyond = [t.name for t in table.terms].index("forearm_beyond")
    # The penalty's own score at the given pose, from frame 0's regions.
    fired = _similarity_by_hand(model, beyond, frame0, cams, pose0)
    gates = np.asarray(model.scene.gates)
    want = np.ones_like(gates)
    want[0, beyond] = np.clip(1.0 - fired, 0.0, 1.0)
    np.testing.assert_allclose(gates, want, atol=1e-5)
    assert 0.0 < want[0, beyond] < 1.0  # the case is not at a clip
    ungated = _model(settings.replace(penalty_gate=False), frames, cams, truth[0])
    np.testing.assert_array_equal(np.asarray(ungated.scene.gates), np.ones_like(gates))

    obs = frames[2][None]
    current = jnp.asarray(truth[2], jnp.float32)
    dyn = model.init_state(current)
    wrist = current[WRIST][None]
    ctx = JointContext(2, current, None, None, dyn, obs)
    got = float(jax.jit(lambda x: model.score(ctx, x))(wrist)[0][0])
    # Each of the wrist's terms scored here by hand at frame 2's pose, without the model's
    # scoring: its region's samples, their histogram against the term's frame-0 reference
    # (region terms), or the elbow's angle past its range in NumPy (the flexion prior).
    cost, names = 0.0, []
    for i in table.of_factor(WRIST):
        t = table.terms[i]
        names.append(t.name)
        if t.region == "flexion":
            pose = np.asarray(truth[2], np.float64)
            s = flexion_past_range(pose, settings.likelihood.max_flexion)
        else:
            s = _similarity_by_hand(model, i, obs, cams, current)
        cost += t.weight * ((1.0 - s) if t.kind == "similarity" else gates[0, i] * s)
    assert names == ["forearm", "hand_disc", "forearm_beyond", "flexion"]
    assert got == pytest.approx(-settings.likelihood.scale * cost, rel=1e-4, abs=1e-3)


def test_a_term_of_one_view_leaves_the_table_of_several():
    """`max_views`: the penalty beyond the elbow scores one view's sequences only; with two
    or three views the table is the rest, in order."""
    names = lambda views: [  # noqa: E731
        t.name
        for t in terms.term_table(
            hjm.Settings().likelihood.terms, chain("tracked"), views=views
        ).terms
    ]
    assert "upper_arm_beyond" in names(1)
    for views in (2, 3):
        assert names(views) == [n for n in names(1) if n != "upper_arm_beyond"]
    unlimited = hjm.Settings().likelihood.terms + (TERMS["elbow_disc"]._replace(name="x"),)
    table = terms.term_table(unlimited, chain("tracked"), views=5)
    assert "x" in [t.name for t in table.terms]
