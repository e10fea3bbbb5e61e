"""Throughput of `track_batch` against tracking the same sequences one by one, in one run.

    python benchmarks/batch.py [--sequences 8] [--frames 120] [--particles 200]

Both paths are compiled first (timed apart); then each is timed over the same in-memory
sequences, several repeats, median reported. Also reports how far each batched track is from
the same sequence tracked alone (mean 3D distance).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import hjm_jax as hjm
from hjm_jax.motions import BUILT_IN, built_in
from hjm_jax.render import Look, complete_body, procedural_background, render_view
from hjm_jax.synth import place_cameras


def sequences(count: int, frames: int) -> list[hjm.Sequence]:
    names = list(BUILT_IN)
    out = []
    for i in range(count):
        rng = np.random.default_rng(i)
        body = complete_body(built_in(names[i % len(names)], frames, 60.0, seed=i))
        cam = place_cameras(np.concatenate(list(body.values())), 1, rng)[0]
        video = render_view(
            cam,
            body,
            background=procedural_background(480, 640, rng),
            look=Look.random(rng),
            rng=rng,
        )
        truth = np.stack([body[k] for k in ("right_shoulder", "right_elbow", "right_wrist")], 1)
        out.append(hjm.Sequence.from_arrays(video, cam, truth[0], truth))
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sequences", type=int, default=8)
    p.add_argument("--frames", type=int, default=120)
    p.add_argument("--particles", type=int, default=200)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--root", default="tracked")
    args = p.parse_args(argv)
    seqs = sequences(args.sequences, args.frames)
    opts = dict(particles=args.particles, root=args.root)
    total = sum(s.num_frames for s in seqs)
    t0 = time.perf_counter()
    single = [hjm.track(s, **opts) for s in seqs[:1]]
    compile_single = time.perf_counter() - t0
    t0 = time.perf_counter()
    hjm.track_batch(seqs, batch_size=args.sequences, **opts)
    compile_batch = time.perf_counter() - t0
    seq_times, batch_times = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        single = [hjm.track(s, **opts) for s in seqs]
        seq_times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        batch = hjm.track_batch(seqs, batch_size=args.sequences, **opts)
        batch_times.append(time.perf_counter() - t0)
    gaps = [
        float(np.linalg.norm(a.joints - b.joints, axis=-1).mean())
        for a, b in zip(single, batch, strict=True)
    ]
    identical = sum(np.array_equal(a.joints, b.joints) for a, b in zip(single, batch, strict=True))
    fps_seq = total / np.median(seq_times)
    fps_batch = total / np.median(batch_times)
    print(
        f"{args.sequences} sequences x {args.frames} frames, N={args.particles}, root {args.root}"
    )
    print(f"one by one : {fps_seq:8.1f} frames/s (first call {compile_single:.1f} s)")
    print(f"batched    : {fps_batch:8.1f} frames/s (first call {compile_batch:.1f} s)")
    print(f"ratio      : {fps_batch / fps_seq:.2f}x")
    print(
        f"batched vs alone: {identical} of {len(seqs)} bit-identical; mean 3D gap max {max(gaps):.4f} mm"
    )
    return {
        "fps_sequential": fps_seq,
        "fps_batch": fps_batch,
        "gaps_mm": gaps,
        "identical": identical,
    }


if __name__ == "__main__":
    main()
