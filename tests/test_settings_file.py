"""Settings from TOML (`--config`, `hjm.load_settings`), every option's help, `--dry-run`."""

import argparse

import pytest
from test_io import make_folder

import hjm_jax as hjm
from hjm_jax.app.cli import build_parser, main
from hjm_jax.errors import InputError
from hjm_jax.settings import TERMS, Histogram, Recovery, Search, Settings
from hjm_jax.settings_file import settings_from_dict, settings_to_toml


def _write(tmp_path, text):
    path = tmp_path / "settings.toml"
    path.write_text(text)
    return path


def test_every_field_round_trips_through_toml(tmp_path):
    changed = Settings(
        sigma=(10.0, 20.0, 30.0),
        layers=3,
        measure_width=False,
        estimator="mean",
        likelihood_scale=7.5,
        recovery=Recovery(after=5, growth=2.0),
        compile=hjm.Compile(fast_frames=True),
        terms=(
            TERMS["upper_arm"],
            TERMS["forearm"],
            TERMS["hand_disc"]._replace(weight=0.25, max_views=2),
        ),
    ).validate()
    loaded = hjm.load_settings(_write(tmp_path, settings_to_toml(changed)))
    assert loaded == changed
    for default in (Settings().validate(), Settings.paper().validate()):
        assert hjm.load_settings(_write(tmp_path, settings_to_toml(default))) == default


def test_component_tables_presets_and_terms(tmp_path):
    text = """
preset = "paper"
[search]
layers = 2
[estimator]
bandwidth = 25             # an int where a float is expected is fine
[likelihood]
terms = ["upper_arm", {name = "fore", region = "limb", joints = [1, 2], factors = [2]}]
[recovery]
after = 4
"""
    s = hjm.load_settings(_write(tmp_path, text))
    assert s.search.layers == 2 and s.estimator.bandwidth == 25.0
    assert isinstance(s.estimator.bandwidth, float)
    # The paper preset underneath.
    assert s.estimator.kind == "mean" and s.proposal.shape == "fixed"
    terms = s.likelihood.terms
    assert [t.name for t in terms] == ["upper_arm", "fore"] and terms[1].joints == (1, 2)
    assert s.recovery == Recovery(after=4)


def test_the_flat_names_of_earlier_files_still_load(tmp_path):
    """Earlier versions' files named every field at the top level (and `[[terms]]` tables):
    they give the same settings as the component form."""
    flat = """
preset = "paper"
layers = 2
mode_bandwidth = 25
sigma = [10.0, 20.0, 30.0]
histogram = "soft"
proposal = "motion"
likelihood_scale = 7.5
lost_similarity = 0.2
width_with_depth_views = true
[recovery]
after = 4
[[terms]]
name = "upper_arm"
region = "limb"
joints = [0, 1]
factors = [0, 1]
"""
    components = """
preset = "paper"
[search]
layers = 2
[estimator]
bandwidth = 25
[dynamics]
step_variance = [10.0, 20.0, 30.0]
[histogram]
kind = "soft"
[proposal]
shape = "motion"
[likelihood]
scale = 7.5
terms = ["upper_arm"]
[regions]
follow_depth = true
[recovery]
after = 4
lost_similarity = 0.2
"""
    old = hjm.load_settings(_write(tmp_path, flat))
    assert old == hjm.load_settings(_write(tmp_path, components))
    assert old.histogram.kind == "soft" and old.dynamics.step_variance == (10.0, 20.0, 30.0)
    assert old.recovery == Recovery(after=4, lost_similarity=0.2)


def test_flat_names_in_python_match_the_components():
    assert Settings(bins=6, layers=2) == Settings(histogram=Histogram(bins=6), search=Search(2))
    assert Settings().replace(histogram="soft").histogram.kind == "soft"
    assert Settings().replace(histogram=Histogram(bins=4)).histogram == Histogram(bins=4)
    assert Settings.paper(layers=3).search.layers == 3
    with pytest.raises(InputError, match="'layerz'"):
        Settings().replace(layerz=2)
    with pytest.raises(ValueError):
        Settings()._replace(bins=6)  # the tuple's own method takes components only


@pytest.mark.parametrize(
    "text, names",
    [
        ("layerz = 2", "'layerz'"),
        ("layers = 2.5", "layers must be a whole number"),
        ("layers = true", "layers must be a whole number"),
        ("measure_width = 1", "measure_width must be true or false"),
        ("sigma = [1.0, 2.0]", "sigma must be a list of 3"),
        ("estimator = 3", "estimator must be a string"),
        ('estimator = "median"', "settings.estimator.kind"),
        ("layers = 0", "settings.search.layers"),
        ('terms = ["upper_arm", "elbo_disc"]', "'elbo_disc'"),
        ('terms = [{name = "x", region = "limb", joints = [1, 2]}]', "'factors'"),
        (
            'terms = [{name = "x", region = "limb", joints = [1, 2], factors = [2], '
            "max_views = 1.5}]",
            "max_views must be a whole number",
        ),
        ("[recovery]\nafterr = 3", "recovery.afterr"),
        ("[histogram]\nbins = 0", "settings.histogram.bins"),
        ("[dynamics]\nkeypoint_step_variance = [1.0, 0.0, 1.0]", "keypoint_step_variance"),
        ('[histogram]\nkind = "fuzzy"', "settings.histogram.kind"),
        ("[search]\nlayers = 2.5", "search.layers must be a whole number"),
        ("bins = 6\n[histogram]\nbins = 5", "histogram.bins is set twice"),
        ("recovery = 3", "recovery must be a table"),
        ('preset = "fast"', "preset"),
        ("layers = ", "not valid TOML"),
    ],
)
def test_bad_files_are_refused_by_name(tmp_path, text, names):
    with pytest.raises(InputError, match=".*") as e:
        hjm.load_settings(_write(tmp_path, text))
    message = str(e.value)
    assert "settings.toml" in message and names in message and "\n" not in message


def test_a_dict_gives_the_same_settings_as_keyword_arguments():
    assert (
        settings_from_dict({"layers": 2, "drift": 0.0}) == Settings(layers=2, drift=0.0).validate()
    )


def _options(parser: argparse.ArgumentParser):
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, p in sub.choices.items():
        for action in p._actions:
            if action.option_strings and not isinstance(action, argparse._HelpAction):
                yield name, p, action


def test_every_option_has_help_that_shows_its_default():
    parser = build_parser()
    seen = 0
    for name, p, action in _options(parser):
        seen += 1
        assert action.help, f"hjm {name} {action.option_strings[0]} has no help"
        text = p.format_help()
        if action.default not in (None, False):
            # the formatter puts "(default: X)" after the option's help
            assert f"(default: {action.default})" in " ".join(text.split()), (name, action.dest)
    assert seen >= 40


def test_config_and_dry_run_through_the_cli(tmp_path, capsys, scene_sequence):
    frames, cam, truth = scene_sequence
    seq = make_folder(tmp_path / "seq", frames[:4], cam, truth[:4])
    config = _write(tmp_path, "[search]\nlayers = 2\n[appearance]\ndrift = 0.0\n")
    out = tmp_path / "t.csv"
    argv = ["track", str(seq), "--config", str(config), "--particles", "30", "--dry-run"]
    assert main(argv + ["--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert not out.exists()  # a dry run writes nothing
    assert "4 frames, 1 view(s)" in printed and "estimated memory" in printed
    assert "N=30 per joint" in printed
    resolved = tmp_path / "resolved.toml"
    resolved.write_text("\n".join(ln for ln in printed.splitlines() if not ln.startswith("#")))
    assert hjm.load_settings(resolved) == Settings(layers=2, drift=0.0).validate()
    bad = _write(tmp_path, "layerz = 2\n")
    assert main(["track", str(seq), "--out", str(out), "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'layerz'" in err and not out.exists()
    assert main(["batch", str(seq), "--out", str(tmp_path / "b"), "--config", str(bad)]) == 2
    assert not (tmp_path / "b").exists()


def test_a_config_reaches_the_filter_in_track_and_batch(tmp_path, capsys, scene_sequence):
    """The same file through `hjm track`, `hjm batch` and Python gives the same track, and
    not the default one."""
    frames, cam, truth = scene_sequence
    seq = make_folder(tmp_path / "seq", frames[:12], cam, truth[:12])
    config = _write(tmp_path, 'image_fraction = 0.0\nestimator = "mean"\n')
    opts = ["--particles", "30", "--root", "fixed", "--config", str(config)]
    assert main(["track", str(seq), "--out", str(tmp_path / "t.csv"), *opts]) == 0
    assert main(["batch", str(seq), "--out", str(tmp_path / "b"), *opts]) == 0
    capsys.readouterr()
    loaded = hjm.load_sequence(seq)
    ours = hjm.track(loaded, particles=30, root="fixed", settings=hjm.load_settings(config))
    ours.save(tmp_path / "api.csv")
    default = hjm.track(loaded, particles=30, root="fixed")
    default.save(tmp_path / "default.csv")
    api = (tmp_path / "api.csv").read_bytes()
    assert (tmp_path / "t.csv").read_bytes() == api == (tmp_path / "b" / "seq.csv").read_bytes()
    assert api != (tmp_path / "default.csv").read_bytes()
