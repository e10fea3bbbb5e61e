"""Throughput of `track_batch` against tracking the same sequences one by one, in one run.

    python benchmarks/batch.py [--sequences 8] [--frames 120] [--particles 200]

Both paths are compiled first (timed apart); then, in each repeat, the same in-memory
sequences are tracked one by one and then batched at each batch size, back to back, and the
medians over repeats are reported (ratios to one by one from the same repeats). Also reports
how far each batched track is from the same sequence tracked alone (mean 3D distance).
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

import hjm_jax as hjm
from hjm_jax.scenes.motions import BUILT_IN, built_in
from hjm_jax.scenes.render import Look, complete_body, procedural_background, render_view
from hjm_jax.scenes.synth import place_cameras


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
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[2, 4, 8])
    args = p.parse_args(argv)
    seqs = sequences(args.sequences, args.frames)
    opts = dict(particles=args.particles, root=args.root)
    total = sum(s.num_frames for s in seqs)
    sizes = sorted({b for b in args.batch_sizes if b <= args.sequences} | {args.sequences})
    t0 = time.perf_counter()
    single = [hjm.track(s, **opts) for s in seqs[:1]]
    compile_single = time.perf_counter() - t0
    t0 = time.perf_counter()
    hjm.track_batch(seqs, batch_size=sizes[-1], **opts)
    compile_batch = time.perf_counter() - t0
    seq_times, batch_times = [], {b: [] for b in sizes}
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        single = [hjm.track(s, **opts) for s in seqs]
        seq_times.append(time.perf_counter() - t0)
        for b in sizes:
            t0 = time.perf_counter()
            batch = hjm.track_batch(seqs, batch_size=b, **opts)
            batch_times[b].append(time.perf_counter() - t0)
    gaps = [
        float(np.linalg.norm(a.joints - b.joints, axis=-1).mean())
        for a, b in zip(single, batch, strict=True)
    ]
    identical = sum(np.array_equal(a.joints, b.joints) for a, b in zip(single, batch, strict=True))
    fps_seq = total / np.median(seq_times)
    fps_batch = {b: total / np.median(t) for b, t in batch_times.items()}
    ratios = {
        b: float(np.median(np.array(seq_times) / np.array(t))) for b, t in batch_times.items()
    }
    print(
        f"{args.sequences} sequences x {args.frames} frames, N={args.particles}, root {args.root}, "
        f"{jax.local_device_count()} device(s), {os.cpu_count()} cores"
    )
    print(f"one by one      : {fps_seq:8.1f} frames/s (first call {compile_single:.1f} s)")
    for b in sizes:
        print(f"batch size {b:<4} : {fps_batch[b]:8.1f} frames/s  ratio {ratios[b]:.2f}x")
    print(f"(first batched call {compile_batch:.1f} s: the program is the single-sequence one)")
    print(
        f"batched vs alone: {identical} of {len(seqs)} bit-identical; mean 3D gap max {max(gaps):.4f} mm"
    )
    return {
        "fps_sequential": fps_seq,
        "fps_batch": fps_batch,
        "ratios": ratios,
        "gaps_mm": gaps,
        "identical": identical,
    }


if __name__ == "__main__":
    main()
