"""The `hjm` command line, in process: outputs, summaries, and bad input as one line, exit 2."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
from helpers import rendered_views
from test_io import make_folder

import hjm_jax as hjm
from hjm_jax import __version__
from hjm_jax.app.cli import main
from hjm_jax.data.camera_files import load_camera
from hjm_jax.data.files import read_joint_csv
from hjm_jax.data.opencv import cv2


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory, scene_sequence):
    frames, cam, truth = scene_sequence
    return make_folder(tmp_path_factory.mktemp("cli") / "seq", frames[:16], cam, truth[:16])


def _one_line_error(capsys, argv, *, contains):
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and contains in err, err
    assert "Traceback" not in err


def test_track_and_eval(seq_dir, tmp_path, capsys):
    out, info = tmp_path / "t.csv", tmp_path / "info.json"
    assert (
        main(
            [
                "track",
                str(seq_dir),
                "--out",
                str(out),
                "--particles",
                "40",
                "--root",
                "fixed",
                "--info",
                str(info),
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert "right_wrist" in printed and "mean mm" in printed  # truth present: the eval summary
    joints = read_joint_csv(out)
    assert joints.shape == (16, 3, 3)
    assert json.loads(info.read_text())["root"] == "fixed"
    assert (
        main(
            [
                "eval",
                str(out),
                str(seq_dir / "truth.csv"),
                "--camera",
                str(seq_dir / "camera.json"),
                "--json",
            ]
        )
        == 0
    )
    result = json.loads(capsys.readouterr().out)
    assert set(result) == {"right_shoulder", "right_elbow", "right_wrist", "camera", "image"}
    assert len(result["right_wrist"]["mean"]) == 3
    # the 2D error against the projections, computed here with cv2 (zero-skew camera)
    cam = load_camera(seq_dir / "camera.json")
    truth = read_joint_csv(seq_dir / "truth.csv")
    rvec, _ = cv2.Rodrigues(np.asarray(cam.R))
    px = [
        cv2.projectPoints(np.ascontiguousarray(p[1:, 2]), rvec, cam.t, cam.K, cam.dist)[0].reshape(
            -1, 2
        )
        for p in (joints, truth)
    ]
    assert cam.K[0, 1] == 0
    np.testing.assert_allclose(
        result["image"]["right_wrist"]["mean_px"],
        np.linalg.norm(px[0] - px[1], axis=-1).mean(),
        rtol=1e-4,
    )
    # eq. (14): mean |error| over frames 1..T-1, independently.
    truth = read_joint_csv(seq_dir / "truth.csv")
    want = np.abs(joints[1:, 2] - truth[1:, 2]).mean(0)
    np.testing.assert_allclose(result["right_wrist"]["mean"], want, atol=1e-9)


def test_overlay_written(seq_dir, tmp_path, capsys):
    import cv2

    out, ov = tmp_path / "t.csv", tmp_path / "o.mp4"
    assert (
        main(
            [
                "track",
                str(seq_dir),
                "--out",
                str(out),
                "--particles",
                "20",
                "--root",
                "fixed",
                "--overlay",
                str(ov),
            ]
        )
        == 0
    )
    cap = cv2.VideoCapture(str(ov))
    n = 0
    while cap.grab():
        n += 1
    assert n == 16
    assert not list(tmp_path.glob(".*tmp"))  # no temporary left behind


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert __version__ in capsys.readouterr().out


@pytest.mark.parametrize(
    "extra,contains",
    [
        (["--particles", "0"], "--particles: must be at least 1"),
        (["--particles", "-3"], "--particles"),
        (["--particles", "2.5"], "--particles: must be a whole number"),
        (["--method", "kalman"], "--method"),
        (["--method", "naive"], "try --root fixed"),
        (["--particles", "1000000000"], "GiB"),
        (["--smooth", "--method", "naive", "--root", "fixed", "--particles", "8"], "--smooth"),
    ],
)
def test_bad_flags(seq_dir, tmp_path, capsys, extra, contains):
    out = tmp_path / "t.csv"
    _one_line_error(capsys, ["track", str(seq_dir), "--out", str(out), *extra], contains=contains)
    assert not out.exists()


def test_bad_outputs_change_nothing(seq_dir, tmp_path, capsys):
    truth_before = (seq_dir / "truth.csv").read_bytes()
    _one_line_error(
        capsys,
        ["track", str(seq_dir), "--out", str(seq_dir / "truth.csv")],
        contains="is one of the inputs",
    )
    assert (seq_dir / "truth.csv").read_bytes() == truth_before
    _one_line_error(
        capsys,
        ["track", str(seq_dir), "--out", str(tmp_path / "no" / "t.csv")],
        contains="does not exist",
    )
    _one_line_error(capsys, ["track", str(seq_dir), "--out", str(tmp_path)], contains="is a folder")
    same = str(tmp_path / "x.csv")
    _one_line_error(
        capsys, ["track", str(seq_dir), "--out", same, "--info", same], contains="same file"
    )
    _one_line_error(
        capsys,
        ["track", str(tmp_path / "missing"), "--out", str(tmp_path / "t.csv")],
        contains="not a folder",
    )
    _one_line_error(
        capsys,
        ["eval", str(tmp_path / "a.csv"), str(seq_dir / "truth.csv")],
        contains="a.csv: file not found",
    )
    _one_line_error(capsys, ["frobnicate"], contains="invalid choice")
    _one_line_error(capsys, [], contains="a command is needed")
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_eval_length_mismatch(seq_dir, tmp_path, capsys):
    lines = (seq_dir / "truth.csv").read_text().splitlines()
    short = tmp_path / "short.csv"
    short.write_text("\n".join(lines[:5]) + "\n")
    _one_line_error(
        capsys, ["eval", str(short), str(seq_dir / "truth.csv")], contains="has 4 frames"
    )


def test_bad_input_is_refused_before_jax_is_imported(seq_dir, tmp_path):
    """Every command answers bad input, flags or files, without loading JAX."""
    broken = tmp_path / "broken"
    shutil.copytree(seq_dir, broken)
    (broken / "camera.json").write_text("{not json")
    out = str(tmp_path / "o.csv")
    cases = [
        ["track", str(seq_dir), "--out", out, "--particles", "x"],
        ["track", str(seq_dir), "--out", out, "--particles", "3000", "--method", "naive"],
        ["track", str(broken), "--out", out],
        ["track", str(seq_dir), "--out", "/proc/o.csv"],
        ["batch", str(tmp_path / "missing"), "--out", str(tmp_path / "b")],
        ["batch", str(seq_dir), "--out", str(tmp_path / "b"), "--num-processes", "2"],
        ["synth", "no-such-motion", "--out", str(tmp_path / "s")],
        ["eval", str(seq_dir / "truth.csv"), str(broken / "camera.json")],
        ["track", str(seq_dir), "--out", out, "--config", str(broken / "camera.json")],
        ["calibrate", str(seq_dir / "frames"), "--board", "checkerboard:5x5:20", "--out", out],
        ["init", str(seq_dir), "--pixels", str(tmp_path / "missing.json")],
    ]
    code = (
        "import sys\n"
        "from hjm_jax.app.cli import main\n"
        f"for argv in {cases!r}:\n"
        "    assert main(argv) == 2, argv\n"
        "    assert 'jax' not in sys.modules, argv\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert run.stderr.count("\n") == len(cases)


def test_ctrl_c_leaves_nothing_and_says_how_far(seq_dir, tmp_path, capsys, monkeypatch):
    import hjm_jax.tracking.api

    def interrupted(seq, options, progress=None):
        progress(1)
        progress(6)
        raise KeyboardInterrupt

    monkeypatch.setattr(hjm_jax.tracking.api, "track_with", interrupted)
    out = tmp_path / "t.csv"
    assert main(["track", str(seq_dir), "--out", str(out)]) == 130
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "interrupted at frame 7 of 16" in err
    assert not out.exists() and not list(tmp_path.iterdir())


def test_outputs_in_unwritable_places_are_refused(seq_dir, tmp_path, capsys):
    # /proc refuses new files even to root, whatever its permission bits say.
    _one_line_error(
        capsys, ["track", str(seq_dir), "--out", "/proc/o.csv"], contains="is not writable"
    )
    _one_line_error(
        capsys, ["synth", "gesture", "--out", "/proc/hjm/seq"], contains="cannot create folders"
    )
    in_the_way = tmp_path / "file"
    in_the_way.write_text("mine")
    _one_line_error(
        capsys,
        ["batch", str(seq_dir), "--out", str(in_the_way / "out")],
        contains="is a file, not a folder",
    )
    assert in_the_way.read_text() == "mine" and sorted(tmp_path.iterdir()) == [in_the_way]


def test_output_folders_are_created_with_their_parents(tmp_path, capsys):
    out = tmp_path / "new" / "deeper" / "seq"
    assert main(["synth", "gesture", "--out", str(out), "--frames", "3"]) == 0
    assert (out / "init.json").is_file() and (out / "truth.csv").is_file()


@pytest.mark.parametrize("kind", ["frames", "video"])
def test_a_failure_mid_run_writes_nothing(tmp_path, capsys, monkeypatch, scene_sequence, kind):
    """Frames that stop reading at frame 30 of 40, after the sequence was loaded and
    validated (a file replaced or a disk failing under a running track): exit 2, one line
    naming the file, and no --out, --info or --overlay file, nor a temporary one, left."""
    import hjm_jax.data.sequence as sequence

    frames, cam, truth = scene_sequence
    seq = make_folder(tmp_path / "seq", frames[:40], cam, truth[:40], kind=kind)
    if kind == "frames":
        read, calls = sequence._read_image, {}

        def failing(path):
            calls[path.name] = calls.get(path.name, 0) + 1
            # the folder's validation reads each image once; the track reads it again
            return None if path.name.startswith("30.") and calls[path.name] > 1 else read(path)

        monkeypatch.setattr(sequence, "_read_image", failing)
        where = "30."
    else:
        raw = sequence.VideoFrames.iter_raw

        def stops(self):
            for t, frame in enumerate(raw(self)):
                if t == 30:
                    raise hjm.InputError(f"{self.path}: cannot decode frame 30")
                yield frame

        monkeypatch.setattr(sequence.VideoFrames, "iter_raw", stops)
        where = "video.mp4"
    outs = tmp_path / "outs"
    outs.mkdir()
    argv = ["track", str(seq), "--out", str(outs / "t.csv"), "--particles", "20"]
    argv += ["--info", str(outs / "i.json"), "--overlay", str(outs / "o.mp4")]
    before = sorted(p.name for p in seq.rglob("*"))
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and where in err and "Traceback" not in err, err
    assert list(outs.iterdir()) == []
    assert sorted(p.name for p in seq.rglob("*")) == before


@pytest.mark.exact
def test_two_processes_write_the_same_csv(tmp_path):
    """Determinism across processes, not just within one: `hjm track` twice in fresh
    interpreters (three views, each its own camera and video, shoulder tracked, every
    default setting), byte-identical."""
    videos, cams, truth = rendered_views(20, seed=4, views=3, scale=0.5)
    seq = make_folder(tmp_path / "seq", videos, cams, truth, kind="cam")
    cmd = [sys.executable, "-c", "import sys; from hjm_jax.app.cli import main; sys.exit(main())"]
    procs = [
        subprocess.Popen(
            [*cmd, "track", str(seq), "--out", str(tmp_path / f"{i}.csv"), "--particles", "50"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    errs = [p.communicate(timeout=300)[1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], errs
    assert (tmp_path / "0.csv").read_bytes() == (tmp_path / "1.csv").read_bytes()
    assert read_joint_csv(tmp_path / "0.csv").shape == (20, 3, 3)
