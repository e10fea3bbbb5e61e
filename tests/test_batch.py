"""Batches: `track_batch` equals `track` per sequence, sharding over devices changes nothing,
`hjm batch` writes every track and the summary and reports broken sequences."""

import contextlib
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import wait_for_file
from test_io import make_folder

import hjm_jax as hjm
from hjm_jax.app.cli import main
from hjm_jax.data.files import read_joint_csv
from hjm_jax.data.sequence import ArrayFrames


@pytest.fixture(scope="module")
def seqs(scene_sequence):
    frames, cam, truth = scene_sequence
    # Different lengths, and a different camera and start for the third.
    moved = cam._replace(t=np.asarray(cam.t) + np.array([30.0, 0.0, 200.0]))
    return [
        hjm.Sequence.from_arrays(frames[:20], cam, truth[0], truth[:20]),
        hjm.Sequence.from_arrays(frames, cam, truth[0], truth),
        hjm.Sequence.from_arrays(frames[5:40], moved, truth[5], truth[5:40]),
    ]


@pytest.mark.exact
def test_batch_matches_single_tracks(seqs):
    opts = dict(particles=40, root="fixed", seed=2)
    batch = hjm.track_batch(seqs, batch_size=4, chunk_size=16, **opts)
    for s, b in zip(seqs, batch, strict=True):
        single = hjm.track(s, chunk_size=16, **opts)
        assert b.joints.shape == single.joints.shape == (s.num_frames, 3, 3)
        # On one device each sequence runs the single-sequence program: bit-identical.
        np.testing.assert_array_equal(b.joints, single.joints)
        np.testing.assert_array_equal(b.info["ess"], single.info["ess"])


SHARDED = """
import json, sys
import numpy as np
sys.path.insert(0, {tests!r})
from helpers import rendered_sequence
import jax, hjm_jax as hjm
frames, cam, truth = rendered_sequence()
seqs = [hjm.Sequence.from_arrays(frames[:n], cam, truth[0], truth[:n]) for n in (20, 48, 33)]
settings = hjm.Settings(image_fraction={fraction})
tracks = hjm.track_batch(seqs, particles=30, root="fixed", seed=1, batch_size=4, chunk_size=16,
                         settings=settings)
print(json.dumps({{"devices": jax.device_count(), "joints": [t.joints.tolist() for t in tracks]}}))
"""


def _start_sharded(devices: int, fraction: float = 0.0) -> subprocess.Popen:
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}"
    env = dict(os.environ, XLA_FLAGS=flags.strip())
    code = SHARDED.format(tests=str(Path(__file__).parent), fraction=fraction)
    return subprocess.Popen(
        [sys.executable, "-c", code],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _result(proc: subprocess.Popen) -> dict:
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


@pytest.mark.exact
@pytest.mark.parametrize("fraction", [0.25])  # with the image-driven proposals (off by default)
def test_sharding_over_two_devices_changes_nothing(fraction):
    """Bit-identical with and without the image-driven proposals (whose rounding differed,
    and tracks diverged by up to 60 mm, when the devices ran one program over a mesh)."""
    one, two = map(_result, [_start_sharded(1, fraction), _start_sharded(2, fraction)])
    assert one["devices"] == 1 and two["devices"] == 2
    # Each device runs the single-sequence program on its own sequence: bit-identical.
    for a, b in zip(one["joints"], two["joints"], strict=True):
        np.testing.assert_array_equal(np.array(a), np.array(b))


def test_hjm_batch_cli(tmp_path, scene_sequence, capsys):
    frames, cam, truth = scene_sequence
    root = tmp_path / "data"
    make_folder(root / "a", frames[:12], cam, truth[:12])
    make_folder(root / "group" / "b", frames[:16], cam, truth[:16])
    broken = make_folder(root / "group" / "c", frames[:8], cam, truth[:8])
    (broken / "camera.json").write_text(json.dumps({"width": 320}))
    out = tmp_path / "out"
    argv = [
        "batch",
        str(root),
        "--out",
        str(out),
        "--particles",
        "20",
        "--root",
        "fixed",
        "--batch-size",
        "2",
    ]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "camera.json" in err
    assert read_joint_csv(out / "a.csv").shape == (12, 3, 3)
    assert read_joint_csv(out / "group" / "b.csv").shape == (16, 3, 3)
    assert not (out / "group" / "c.csv").exists()
    summary = (out / "hjm-batch-summary.csv").read_text().splitlines()
    assert summary[0].startswith("sequence,frames,status")
    assert any(line.startswith("mean of 2") for line in summary)
    assert any("failed" in line for line in summary)
    assert (out / "hjm-batch-summary.md").exists()
    # Each track equals `hjm track` on that sequence alone, same seed: the same CSV bytes.
    alone = hjm.track(hjm.load_sequence(root / "a"), particles=20, root="fixed")
    alone.save(tmp_path / "alone.csv")
    assert (tmp_path / "alone.csv").read_bytes() == (out / "a.csv").read_bytes()
    # ROOT itself a sequence folder: DIR/<its name>.csv.
    assert (
        main(["batch", str(root / "a"), "--out", str(out), "--particles", "20", "--root", "fixed"])
        == 0
    )
    assert (out / "a.csv").exists()


class _BreaksAt(ArrayFrames):
    """Frames that fail to read after `n` of them, as a truncated file would."""

    def __init__(self, frames, n):
        super().__init__(frames)
        self.n = n

    def iter_raw(self):
        yield from self.frames[: self.n]
        raise hjm.InputError("broken.mp4: cannot decode frame 10")


def test_a_stream_that_fails_stops_the_batch_with_its_own_error(seqs):
    broken = hjm.Sequence.from_arrays(seqs[1].views[0].frames, seqs[1].cameras, seqs[1].init)
    broken.views[0] = _BreaksAt(seqs[1].views[0].frames, 10)
    with pytest.raises(hjm.InputError, match="broken.mp4: cannot decode frame 10"):
        hjm.track_batch(
            [seqs[0], broken, seqs[2]], particles=20, root="fixed", batch_size=3, chunk_size=8
        )


@contextlib.contextmanager
def _reserved_port():
    """A localhost port that stays bound (SO_REUSEPORT, not listening) while the block runs:
    no other socket of this machine is handed it meanwhile, and the coordinator's server
    (gRPC binds with SO_REUSEPORT too) can still take it: no gap between choosing a port and
    using it for another test's coordinator to fall into."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        s.bind(("localhost", 0))
        yield s.getsockname()[1]


@pytest.mark.exact
def test_hjm_batch_over_two_processes_matches_one(tmp_path, scene_sequence):
    """Two localhost processes (jax.distributed), each tracking its share: the same tracks
    as one process, every one written, one summary."""
    frames, cam, truth = scene_sequence
    root = tmp_path / "data"
    for i, n in enumerate((12, 16, 10, 14, 9)):
        make_folder(root / f"s{i}", frames[:n], cam, truth[:n])
    opts = ["--particles", "20", "--root", "fixed", "--batch-size", "2"]
    assert main(["batch", str(root), "--out", str(tmp_path / "one"), *opts]) == 0
    cmd = [sys.executable, "-c", "import sys; from hjm_jax.app.cli import main; sys.exit(main())"]
    with _reserved_port() as port:
        procs = [
            subprocess.Popen(
                [*cmd, "batch", str(root), "--out", str(tmp_path / "two"), *opts]
                + [
                    "--coordinator",
                    f"localhost:{port}",
                    "--num-processes",
                    "2",
                    "--process-id",
                    str(i),
                ],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            for i in range(2)
        ]
        outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    assert "tracked 5 of 5 sequences" in outs[0][0]
    assert "process 1: tracked its share" in outs[1][0]
    assert not any("Gloo" in o + e for o, e in outs)  # no native chatter
    for i in range(5):
        one = read_joint_csv(tmp_path / "one" / f"s{i}.csv")
        np.testing.assert_array_equal(read_joint_csv(tmp_path / "two" / f"s{i}.csv"), one)
    assert (tmp_path / "two" / "hjm-batch-summary.csv").read_text() == (
        tmp_path / "one" / "hjm-batch-summary.csv"
    ).read_text()


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--num-processes", "2"], "go together"),
        (["--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"], "HOST:PORT"),
        (["--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"], "must be below"),
        (["--distributed", "--process-id", "0"], "leave out"),
    ],
)
def test_hjm_batch_process_options_are_checked(tmp_path, flags, message, capsys):
    assert main(["batch", str(tmp_path), "--out", str(tmp_path / "o"), *flags]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err


def test_ctrl_c_during_hjm_batch_keeps_whole_tracks_and_says_so(
    tmp_path, scene_sequence, capsys, monkeypatch
):
    import hjm_jax.tracking.api

    frames, cam, truth = scene_sequence
    root = tmp_path / "data"
    for name in ("a", "b", "c"):
        make_folder(root / name, frames[:8], cam, truth[:8])
    calls = []
    real = hjm_jax.tracking.api.track_batch

    def interrupted_second_time(seqs, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(seqs, **kwargs)

    monkeypatch.setattr(hjm_jax.tracking.api, "track_batch", interrupted_second_time)
    out = tmp_path / "out"
    argv = ["batch", str(root), "--out", str(out), "--particles", "10", "--root", "fixed"]
    assert main([*argv, "--batch-size", "1"]) == 130
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "interrupted; 1 of 3 tracks written" in err
    assert sorted(p.name for p in out.iterdir()) == ["a.csv"]  # whole, no temporary files
    assert read_joint_csv(out / "a.csv").shape == (8, 3, 3)


def test_hjm_batch_distributed_outside_a_cluster_says_so(tmp_path, scene_sequence):
    frames, cam, truth = scene_sequence
    make_folder(tmp_path / "data" / "a", frames[:4], cam, truth[:4])
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "OMPI_", "PMI_"))}
    run = subprocess.run(
        [sys.executable, "-c", "import sys; from hjm_jax.app.cli import main; sys.exit(main())"]
        + ["batch", str(tmp_path / "data"), "--out", str(tmp_path / "out"), "--distributed"],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 2
    assert run.stderr.count("\n") == 1 and "--distributed: no cluster found" in run.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("bad", [0, -1, 2.0, True, "4"])
def test_chunk_and_batch_sizes_must_be_positive_whole_numbers(seqs, bad):
    with pytest.raises(hjm.InputError, match="chunk_size: must be a positive whole number"):
        hjm.track(seqs[0], particles=10, chunk_size=bad)
    with pytest.raises(hjm.InputError, match="--batch-size: must be a positive whole number"):
        hjm.track_batch(seqs, particles=10, batch_size=bad)


def test_resume_finishes_a_killed_run_with_the_same_summary(tmp_path, scene_sequence):
    """`hjm batch` killed (SIGKILL) after its first track, then run again with --resume:
    the tracks already written are kept as they are, an incomplete one is redone, and the
    summary equals an uninterrupted run's byte for byte."""
    frames, cam, truth = scene_sequence
    root = tmp_path / "data"
    for i, n in enumerate((10, 12, 9, 11)):
        make_folder(root / f"s{i}", frames[:n], cam, truth[:n])
    opts = ["--particles", "20", "--root", "fixed", "--batch-size", "1"]
    whole = tmp_path / "whole"
    assert main(["batch", str(root), "--out", str(whole), *opts]) == 0
    out = tmp_path / "out"
    cmd = [sys.executable, "-c", "import sys; from hjm_jax.app.cli import main; sys.exit(main())"]
    out.mkdir()
    proc = subprocess.Popen(
        [*cmd, "batch", str(root), "--out", str(out), *opts],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        wait_for_file(out / "s0.csv", proc)
        proc.kill()
    finally:
        proc.wait(timeout=60)
    assert (out / "s0.csv").exists() and not (out / "hjm-batch-summary.csv").exists()
    kept = {p.name: p.stat().st_mtime_ns for p in out.glob("s*.csv")}
    # a track cut short (as by a full disk outside the atomic write) is not complete
    (out / "s3.csv").write_text((whole / "s3.csv").read_text().splitlines()[0] + "\n0,1,2,3\n")
    kept.pop("s3.csv", None)
    assert main(["batch", str(root), "--out", str(out), *opts, "--resume"]) == 0
    for name, mtime in kept.items():
        assert (out / name).stat().st_mtime_ns == mtime  # kept, not tracked again
    for i in range(4):
        assert (out / f"s{i}.csv").read_bytes() == (whole / f"s{i}.csv").read_bytes()
    for summary in ("hjm-batch-summary.csv", "hjm-batch-summary.md"):
        assert (out / summary).read_bytes() == (whole / summary).read_bytes()


class _Store:
    """A key-value client as the coordination service's: `key_value_set`, `key_value_try_get`
    (NOT_FOUND for a missing key), and every key of some processes never written."""

    def __init__(self, silent=(), broken=False):
        self.data, self.silent, self.broken = {}, set(silent), broken

    def key_value_set(self, key, value, allow_overwrite=False):
        self.data[key] = value

    def key_value_try_get(self, key):
        if self.broken:
            raise RuntimeError("UNAVAILABLE: failed to connect to all addresses")
        if key not in self.data:
            raise RuntimeError(f"NOT_FOUND: {key} not found")
        return self.data[key]


class _Clock:
    """A stand-in for the `time` module: `sleep` moves `monotonic` on, nothing waits."""

    def __init__(self):
        self.now, self.sleeps = 1000.0, 0

    def monotonic(self):
        return self.now

    def sleep(self, seconds):
        self.now += seconds
        self.sleeps += 1


def test_exchange_gathers_in_order_and_names_a_process_that_stopped(monkeypatch):
    from hjm_jax.app import distributed

    clock = _Clock()
    monkeypatch.setattr(distributed, "time", clock)
    store = _Store()
    store.key_value_set("hjm/result/1", json.dumps({"rows": [1]}))
    store.key_value_set("hjm/result/2", json.dumps({"rows": [2]}))
    got = distributed.exchange(store, 0, 3, {"rows": [0]}, dead_after=1.0)
    assert got == [{"rows": [0]}, {"rows": [1]}, {"rows": [2]}] and clock.sleeps == 0
    # process 2 gave nothing, and its beat does not move: named once dead_after has passed
    store = _Store()
    store.key_value_set("hjm/result/1", json.dumps({}))
    store.key_value_set("hjm/beat/2", "7")
    start = clock.now
    with pytest.raises(distributed.ProcessLost, match="no sign of life") as e:
        distributed.exchange(store, 0, 3, {}, dead_after=5.0)
    assert e.value.ranks == [2] and 5.0 < clock.now - start <= 5.0 + 0.2 + 1e-9

    # a beat that moves keeps a slow process alive past dead_after; its result then arrives
    class _Slow(_Store):
        def key_value_try_get(self, key):
            if key == "hjm/beat/1":
                return str(clock.sleeps)  # it beats between every two polls
            if key == "hjm/result/1" and clock.now - start >= 30.0:
                return json.dumps({"rows": [1]})
            return super().key_value_try_get(key)

    start = clock.now
    got = distributed.exchange(_Slow(), 0, 2, {"rows": [0]}, dead_after=5.0)
    assert got == [{"rows": [0]}, {"rows": [1]}] and clock.now - start >= 30.0
    with pytest.raises(distributed.ProcessLost, match="coordinator is unreachable") as e:
        distributed.exchange(_Store(broken=True), 1, 2, {}, dead_after=0.5)
    assert e.value.ranks == [0]


def test_a_killed_process_makes_the_others_exit_2_and_resume_finishes(tmp_path, scene_sequence):
    """Two localhost processes; process 1 is killed (SIGKILL) once it has written a track.
    Process 0 finishes its share, then exits 2 with one line naming process 1 instead of
    waiting for it; the same command with --resume on both finishes the run, with the
    summary of an uninterrupted single-process run."""
    frames, cam, truth = scene_sequence
    root = tmp_path / "data"
    for i, n in enumerate((12, 16, 10, 14, 9, 11)):
        make_folder(root / f"s{i}", frames[:n], cam, truth[:n])
    opts = ["--particles", "20", "--root", "fixed", "--batch-size", "1"]
    assert main(["batch", str(root), "--out", str(tmp_path / "one"), *opts]) == 0
    cmd = [sys.executable, "-c", "import sys; from hjm_jax.app.cli import main; sys.exit(main())"]
    out = tmp_path / "two"
    env = dict(os.environ, HJM_PEER_TIMEOUT="10")

    def start(port, extra=()):
        return [
            subprocess.Popen(
                [*cmd, "batch", str(root), "--out", str(out), *opts, *extra]
                + ["--coordinator", f"localhost:{port}", "--num-processes", "2"]
                + ["--process-id", str(i)],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                env=env,
            )
            for i in range(2)
        ]

    out.mkdir()
    with _reserved_port() as port:
        procs = start(port)
        try:
            # process 1 tracks s1, s3, s5: kill it after its first
            wait_for_file(out / "s1.csv", procs[1])
            procs[1].kill()
            _, err0 = procs[0].communicate(timeout=120)
        finally:
            for p in procs:
                p.kill()
                p.wait(timeout=60)
    assert procs[0].returncode == 2, err0
    assert err0.count("\n") == 1 and "process 1 stopped" in err0 and "--resume" in err0, err0
    assert not (out / "hjm-batch-summary.csv").exists()
    with _reserved_port() as port:
        procs = start(port, ["--resume"])
        outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    for i in range(6):
        assert (out / f"s{i}.csv").read_bytes() == (tmp_path / "one" / f"s{i}.csv").read_bytes()
    assert (out / "hjm-batch-summary.csv").read_bytes() == (
        tmp_path / "one" / "hjm-batch-summary.csv"
    ).read_bytes()
