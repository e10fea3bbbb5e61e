"""The whole recording: forward only against the backward pass, with and without background
plates, images alone and with keypoints, on real human motion rendered under the conditions
of real recordings (static cameras).

    python benchmarks/offline.py --motions ../shared/motions
    python benchmarks/offline.py --motions DIR --views 1 --seeds 0 1 --frames 240

Each motion file is rendered like `hjm synth --realistic --arm both --keypoints csv` (a small
subject 3-5 m away, plain clothing, a photograph behind, cameras with skew and distortion,
the simulated detector's keypoints of both arms beside every view) and its right arm is
tracked eight ways per tracker seed: images alone or with the keypoints, without or with the
foreground terms against the background plates (`plates.with_plates`, weight 0.5), forward
only or smoothed (`smooth=True`). Errors are mean 3D mm and mean px in view 0 over frames
1..T-1 per joint, the do-nothing track beside them; each way is also paired against the
forward pass of the same evidence and plates (mean and standard error of the difference).
Cost: ms/frame of the forward pass and of the backward pass, from the smoothed runs after
each way's first (compilation apart).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import jax
import numpy as np
from both_arms import errors, render
from plates import with_plates
from run import machine

import hjm_jax as hjm

# (evidence, plates, smooth) of every way tracked.
WAYS = list(itertools.product(("images", "keypoints"), (False, True), (False, True)))


def name(way) -> str:
    evidence, plates, smooth = way
    return f"{evidence}{', plates' if plates else ''}{', smoothed' if smooth else ''}"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--motions", type=Path, required=True, help="a folder of motion files")
    ap.add_argument("--views", type=int, nargs="+", default=[1, 3])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="tracker seeds")
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--json", type=Path, help="write every run here too")
    args = ap.parse_args(argv)
    files = sorted(args.motions.glob("*.csv"))
    if not files:
        sys.exit(f"{args.motions}: no motion files")
    print(f"# {machine()}, jax {jax.__version__}")
    runs = []
    for views in args.views:
        print(f"\n{views} view(s): shoulder / elbow / wrist, mm (px in view 0)")
        for path in files:
            folder = render(path, views, 0, args.frames, arm="both", keypoints="csv")
            full = hjm.load_sequence(folder, arm="right")
            still = np.broadcast_to(full.truth[:1], full.truth.shape)
            nothing = errors(full.cameras[0], still, full.truth)
            runs.append(dict(views=views, motion=path.stem, way="nothing", seed=-1, e=nothing))
            for seed, way in itertools.product(args.seeds, WAYS):
                evidence, plates, smooth = way
                seq = full if evidence == "keypoints" else full.without_keypoints()
                settings = with_plates(0.5) if plates else hjm.Settings()
                got = hjm.track(seq, seed=seed, settings=settings, smooth=smooth)
                e = errors(seq.cameras[0], got.joints, seq.truth)
                frames = seq.num_frames - 1
                ms = [1000 * got.timing.get(k, 0.0) / frames for k in ("filter_s", "smooth_s")]
                runs.append(
                    dict(views=views, motion=path.stem, way=name(way), seed=seed, e=e, ms=ms)
                )
                cell = " / ".join(f"{m:.0f} ({p:.1f})" for m, p in zip(*e, strict=True))
                print(f"| {path.stem} | {seed} | {name(way)} | {cell} |", flush=True)
        summarise([r for r in runs if r["views"] == views], views)
    if args.json:
        args.json.write_text(
            json.dumps(
                [{**r, "e": [np.asarray(x).tolist() for x in r["e"]]} for r in runs], indent=1
            )
        )


def summarise(runs, views) -> None:
    """The mean of each way, and each smoothed way paired against its forward pass."""
    print(f"\n{views} view(s), means over {len({r['motion'] for r in runs})} sequences")
    print("| way | mm | px | smoothed - forward, mm (se) | fwd / bwd ms/frame |")
    print("|---|---|---|---|---|")
    by = {}
    for r in runs:
        by.setdefault(r["way"], {})[(r["motion"], r["seed"])] = r
    for way in ["nothing", *map(name, WAYS)]:
        rows = by.get(way, {})
        if not rows:
            continue
        mm = np.mean([r["e"][0] for r in rows.values()], 0)
        px = np.mean([r["e"][1] for r in rows.values()], 0)
        paired, cost = "", ""
        if way.endswith("smoothed"):
            base = by[way.removesuffix(", smoothed")]
            d = np.array([r["e"][0] - base[k]["e"][0] for k, r in rows.items()])
            se = d.std(0, ddof=1) / np.sqrt(len(d)) if len(d) > 1 else np.zeros(3)
            paired = " / ".join(f"{a:+.1f} ({b:.1f})" for a, b in zip(d.mean(0), se, strict=True))
            warm = [r["ms"] for r in list(rows.values())[1:]] or [r["ms"] for r in rows.values()]
            cost = " / ".join(f"{x:.2f}" for x in np.median(warm, 0))
        print(
            f"| {way} | {' / '.join(f'{x:.0f}' for x in mm)} | "
            f"{' / '.join(f'{x:.1f}' for x in px)} | {paired} | {cost} |"
        )


if __name__ == "__main__":
    sys.exit(main())
