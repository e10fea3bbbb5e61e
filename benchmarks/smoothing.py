"""The backward pass (`track(..., smooth=True)`) against the forward pass alone: accuracy per
joint and the cost of each pass, on real human motion rendered under the conditions of real
recordings.

    python benchmarks/smoothing.py --motions ../shared/motions
    python benchmarks/smoothing.py --motions DIR --views 1 --seeds 0 1 --frames 240

Each motion file's right arm is rendered as `benchmarks/both_arms.py` renders both (like
`hjm synth --realistic`: a small subject 3-5 m away, plain clothing, a photograph behind,
cameras with skew and distortion) and tracked at
the defaults forward only and smoothed, per tracker seed. Errors are mean 3D mm and mean px in
view 0 over frames 1..T-1 per joint, the do-nothing track (frame 0's pose held) beside them.
Cost: the forward pass's ms/frame (filter_s, compile included on a first call) and the
backward pass's (smooth_s), both from the same smoothed run, warm (the second sequence on).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import numpy as np
from both_arms import errors, render
from run import machine

import hjm_jax as hjm


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--motions", type=Path, required=True, help="a folder of motion files")
    ap.add_argument("--views", type=int, nargs="+", default=[1, 3])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="tracker seeds")
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--json", type=Path, help="write every row here too")
    args = ap.parse_args(argv)
    files = sorted(args.motions.glob("*.csv"))
    print(f"# {machine()}, jax {jax.__version__}")
    rows = []
    for views in args.views:
        print(f"\n{views} view(s): shoulder / elbow / wrist, mm (px in view 0)")
        print("| motion | seed | do nothing | forward | smoothed | fwd / bwd ms/frame |")
        print("|---|---|---|---|---|---|")
        for path in files:
            seq = hjm.load_sequence(render(path, views, 0, args.frames, arm="right"))
            cam = seq.cameras[0]
            still = np.broadcast_to(seq.truth[:1], seq.truth.shape)
            nothing = errors(cam, still, seq.truth)
            for seed in args.seeds:
                fwd = hjm.track(seq, seed=seed)
                smooth = hjm.track(seq, seed=seed, smooth=True)
                a, b = errors(cam, fwd.joints, seq.truth), errors(cam, smooth.joints, seq.truth)
                frames = seq.num_frames - 1
                ms = (
                    1000 * smooth.timing["filter_s"] / frames,
                    1000 * smooth.timing["smooth_s"] / frames,
                )
                cell = lambda e: " / ".join(f"{m:.0f} ({p:.0f})" for m, p in zip(*e, strict=True))  # noqa: E731
                print(
                    f"| {path.stem} | {seed} | {cell(nothing)} | {cell(a)} | {cell(b)} "
                    f"| {ms[0]:.2f} / {ms[1]:.2f} |",
                    flush=True,
                )
                rows.append(
                    dict(
                        motion=path.stem,
                        views=views,
                        seed=seed,
                        nothing=[x.tolist() for x in nothing],
                        forward=[x.tolist() for x in a],
                        smoothed=[x.tolist() for x in b],
                        ms=ms,
                    )
                )
        sel = [r for r in rows if r["views"] == views]
        for name in ("forward", "smoothed"):
            mm = np.mean([r[name][0] for r in sel], 0)
            px = np.mean([r[name][1] for r in sel], 0)
            print(
                f"mean {name}: "
                + " / ".join(f"{m:.1f} ({p:.1f})" for m, p in zip(mm, px, strict=True))
            )
        diff = np.array([np.array(r["smoothed"][0]) - np.array(r["forward"][0]) for r in sel])
        se = diff.std(0, ddof=1) / np.sqrt(len(diff)) if len(diff) > 1 else np.zeros(3)
        print(
            "smoothed - forward, mm (mean +- se): "
            + " / ".join(f"{m:+.1f} +- {s:.1f}" for m, s in zip(diff.mean(0), se, strict=True))
        )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    sys.exit(main())
