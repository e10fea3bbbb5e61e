"""Background plates: the defaults against the defaults with the "foreground" terms (each
limb's samples unlike the view's background plate, `hjm_jax.data.plates`), on real human
motion rendered under the conditions of real recordings (static cameras).

    python benchmarks/plates.py --motions ../shared/motions
    python benchmarks/plates.py --motions DIR --views 1 --seeds 0 1 --weights 0.5 1

Each motion file's right arm is rendered as `benchmarks/both_arms.py` renders both, and
tracked at the defaults, then with the two foreground terms added at each weight, per
tracker seed. Errors are mean 3D mm and mean px in view 0 over frames 1..T-1 per joint.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np
from both_arms import errors, render
from run import machine

import hjm_jax as hjm
from hjm_jax.settings import DEFAULT_TERMS, TERMS


def with_plates(weight: float) -> hjm.Settings:
    """The defaults with both foreground terms at `weight`."""
    extra = tuple(
        TERMS[n]._replace(weight=weight) for n in ("upper_arm_foreground", "forearm_foreground")
    )
    return hjm.Settings().replace(terms=DEFAULT_TERMS + extra)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--motions", type=Path, required=True, help="a folder of motion files")
    ap.add_argument("--views", type=int, nargs="+", default=[1, 3])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="tracker seeds")
    ap.add_argument("--weights", type=float, nargs="+", default=[0.5])
    ap.add_argument("--frames", type=int, default=240)
    args = ap.parse_args(argv)
    files = sorted(args.motions.glob("*.csv"))
    configs = {"defaults": hjm.Settings()}
    configs.update({f"plates w={w:g}": with_plates(w) for w in args.weights})
    print(f"# {machine()}, jax {jax.__version__}")
    for views in args.views:
        print(f"\n{views} view(s): shoulder / elbow / wrist, mean 3D mm (px in view 0)")
        print("| motion | seed | " + " | ".join(configs) + " |")
        print("|---|---|" + "---|" * len(configs))
        results = {name: [] for name in configs}
        for path in files:
            seq = hjm.load_sequence(render(path, views, 0, args.frames, arm="right"))
            cam = seq.cameras[0]
            for seed in args.seeds:
                cells = []
                for name, settings in configs.items():
                    e = errors(cam, hjm.track(seq, seed=seed, settings=settings).joints, seq.truth)
                    results[name].append(e)
                    cells.append(" / ".join(f"{m:.0f} ({p:.0f})" for m, p in zip(*e, strict=True)))
                print(f"| {path.stem} | {seed} | " + " | ".join(cells) + " |", flush=True)
        base = np.array([mm for mm, _ in results["defaults"]])
        for name, rows in results.items():
            mm = np.array([m for m, _ in rows])
            px = np.array([p for _, p in rows])
            diff = mm - base
            se = diff.std(0, ddof=1) / np.sqrt(len(diff)) if len(diff) > 1 else np.zeros(3)
            print(
                f"mean {name}: "
                + " / ".join(
                    f"{m:.1f} ({p:.1f})" for m, p in zip(mm.mean(0), px.mean(0), strict=True)
                )
                + "; against the defaults "
                + " / ".join(f"{d:+.1f} +- {s:.1f}" for d, s in zip(diff.mean(0), se, strict=True))
            )


if __name__ == "__main__":
    sys.exit(main())
