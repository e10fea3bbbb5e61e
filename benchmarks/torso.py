"""The torso as the root (`Torso.use="auto"`) against free shoulders (`"off"`): accuracy per
joint and cost, both arms and one arm, on real human motion rendered under the conditions of
real recordings.

    python benchmarks/torso.py --motions ../shared/motions
    python benchmarks/torso.py --motions DIR --views 1 --seeds 0 --arms both --frames 120

Each motion file is rendered like `hjm synth --realistic` (a small subject 3-5 m away, plain
clothing, a photograph behind; init.json holds the other shoulder, the neck and the pelvis
beside the arms) and tracked at the defaults but for `Torso.use`, with each tracker seed.
Errors: mean 3D mm and mean px in view 0 over frames 1..T-1 per joint, the do-nothing track
(frame 0's pose held) beside them; each sequence's row, then the means and the paired
differences (torso less free) with their standard errors over sequences and seeds. Cost:
one 64-frame chunk on the device, the median of 5 warm repeats, torso against free side by
side in one process.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np
from both_arms import errors, mean_cells, render
from cost import FRAMES
from run import chunk_timer, machine

import hjm_jax as hjm
from hjm_jax.joints import joint_names

WAYS = ("off", "auto")


def settings(use: str) -> hjm.Settings:
    return hjm.Settings(torso=hjm.Torso(use=use))


def accuracy(folder: Path, arm: str, seeds: list[int]) -> dict:
    """{way: [(mm (J,), px (J,)) per seed]}, and "still" for the do-nothing track."""
    seq = hjm.load_sequence(folder, arm=arm)
    cam = seq.cameras[0]
    out = {"still": [errors(cam, np.broadcast_to(seq.init, seq.truth.shape), seq.truth)]}
    for use in WAYS:
        out[use] = [
            errors(cam, hjm.track(seq, seed=s, settings=settings(use)).joints, seq.truth)
            for s in seeds
        ]
    return out


def cost(folder: Path, arm: str, repeats: int = 5) -> dict:
    """ms/frame (median, min, max) of one chunk with the torso and without."""
    seq = hjm.load_sequence(folder, arm=arm)
    packed = np.concatenate([c[:n] for n, c in seq.packed_chunks(FRAMES)])
    timers = {}
    for use in WAYS:
        _, once = chunk_timer(seq, packed, "hjm", 200, FRAMES, "tracked", settings(use))
        once()  # compiles
        timers[use] = once
    runs = {use: [] for use in WAYS}
    for _ in range(repeats):  # alternated, so both see the same machine
        for use in WAYS:
            runs[use].append(1000 * timers[use]() / FRAMES)
    return {u: (float(np.median(r)), min(r), max(r)) for u, r in runs.items()}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--motions", required=True, help="a folder of motion files with both arms")
    p.add_argument("--views", default="1,3", help="view counts, comma-separated")
    p.add_argument("--seeds", default="0,1", help="tracker seeds, comma-separated")
    p.add_argument("--arms", default="both,right", help="arms, comma-separated")
    p.add_argument("--frames", type=int, default=240, help="frames of each motion file")
    p.add_argument("--limit", type=int, default=0, help="motion files (0: all)")
    p.add_argument("--no-cost", action="store_true", help="skip the cost measurement")
    args = p.parse_args(argv)
    files = sorted(Path(args.motions).glob("*.csv"))[: args.limit or None]
    if not files:
        sys.exit(f"{args.motions}: no motion files")
    seeds = [int(s) for s in args.seeds.split(",")]
    print(f"machine: {machine()}, jax {jax.__version__}")
    for arm in args.arms.split(","):
        names = [n.replace("_", " ") for n in joint_names(arm)]
        for views in (int(v) for v in args.views.split(",")):
            print(f"\n{arm} arm(s), {views} view(s), N=200, {args.frames} frames, seeds {seeds}")
            print("| sequence | torso | " + " | ".join(names) + " |")
            print("|---|---|" + "---|" * len(names))
            rows = {w: [] for w in ("still", *WAYS)}
            for path in files:
                folder = render(path, views, 0, args.frames, arm)
                for way, got in accuracy(folder, arm, seeds).items():
                    rows[way] += got
                    print(f"| {path.stem} | {way} | {mean_cells(got)} |", flush=True)
            for way, got in rows.items():
                print(f"| mean of {len(got)} | {way} | {mean_cells(got)} |")
            diff = np.array([a[0] - b[0] for a, b in zip(rows["auto"], rows["off"], strict=True)])
            se = diff.std(0, ddof=1) / np.sqrt(len(diff)) if len(diff) > 1 else diff[0] * np.nan
            parts = " | ".join(
                f"{m:+.0f} +- {s:.0f}" for m, s in zip(diff.mean(0), se, strict=True)
            )
            print(f"| torso - free, mm | mean +- se | {parts} |")
            if not args.no_cost:
                c = cost(render(files[0], views, 0, max(args.frames, FRAMES + 1), arm), arm)
                (t, tl, th), (f, fl, fh) = c["auto"], c["off"]
                print(
                    f"cost: torso {t:.2f} [{tl:.2f}, {th:.2f}] ms/frame, free {f:.2f} "
                    f"[{fl:.2f}, {fh:.2f}], ratio {t / f:.2f}"
                )


if __name__ == "__main__":
    main()
