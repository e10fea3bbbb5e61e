"""Three views beat one: `hjm track` on a `cam*/` folder of realistic renders (a small subject
in plain clothes over photographs, 3-5 m away) against the same sequence's first view alone."""

import shutil

import numpy as np

from hjm_jax.app.cli import main
from hjm_jax.data.evaluation import evaluate
from hjm_jax.data.files import read_joint_csv

# (motion, render seed), fixed in advance, run with filter seed 0. Measured at the defaults
# (2026-12-15), elbow / wrist mean 3D error, three views vs one: throw 0 18.9 / 20.6 vs
# 88.1 / 81.6 mm, reach 0 20.2 / 20.4 vs 22.9 / 22.6 mm; over those and throw 1, reach 1
# with filter seeds 0-1 (8 runs), three views 15-24 mm every run, one view 11-343 mm.
SEQUENCES = (("throw", 0), ("reach", 0))


def test_three_views_beat_one_through_the_command_line(tmp_path, capsys):
    errors = {3: [], 1: []}
    for motion, seed in SEQUENCES:
        three = tmp_path / f"{motion}{seed}"
        argv = ["synth", motion, "--realistic", "--views", "3", "--frames", "60"]
        assert main([*argv, "--seed", str(seed), "--out", str(three)]) == 0
        one = tmp_path / f"{motion}{seed}-cam0"
        one.mkdir()
        for name in ("cam0/video.mp4", "cam0/camera.json", "init.json", "truth.csv"):
            shutil.copy(three / name, one / name.split("/")[-1])
        truth = read_joint_csv(three / "truth.csv")
        for views, folder in ((3, three), (1, one)):
            out = tmp_path / f"{folder.name}.csv"
            assert main(["track", str(folder), "--out", str(out)]) == 0
            ev = evaluate(read_joint_csv(out), truth)
            errors[views].append([ev[j]["mean_3d"] for j in ("right_elbow", "right_wrist")])
    capsys.readouterr()
    three, one = np.asarray(errors[3]), np.asarray(errors[1])
    # Bounds: three views' mean below 0.8 of one view's (measured 0.35 and 0.39), and every
    # three-view run under 36 mm (measured 24 at most; 1.5 times that).
    assert np.all(three.mean(0) < 0.8 * one.mean(0)), (three, one)
    assert three.max() < 36.0, three
