"""Batches: `track_batch` equals `track` per sequence, sharding over devices changes nothing,
`hjm batch` writes every track and the summary and reports broken sequences."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_io import make_folder

import hjm_jax as hjm
from hjm_jax.cli import main
from hjm_jax.io import read_joint_csv
from hjm_jax.sequence import ArrayFrames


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
tracks = hjm.track_batch(seqs, particles=30, root="fixed", seed=1, batch_size=4, chunk_size=16)
print(json.dumps({{"devices": jax.device_count(), "joints": [t.joints.tolist() for t in tracks]}}))
"""


def _run_sharded(devices: int) -> dict:
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    code = SHARDED.format(tests=str(Path(__file__).parent))
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_sharding_over_two_devices_changes_nothing():
    one, two = _run_sharded(1), _run_sharded(2)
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
    # Each track equals `hjm track` on that sequence alone, same seed (within 1 mm mean).
    alone = hjm.track(hjm.load_sequence(root / "a"), particles=20, root="fixed")
    gap = np.linalg.norm(read_joint_csv(out / "a.csv") - alone.joints, axis=-1).mean()
    assert gap <= 1.0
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
