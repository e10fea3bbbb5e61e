"""Views x refinement: 1, 2 and 3 views of the same realistic sequences, with gradient
refinement off and on, the MCMC variant, view weighting, and the search options, N=200.

    python benchmarks/views.py                      # every motion class x 3 seeds
    python benchmarks/views.py --only default,refine --view-counts 3
    python benchmarks/views.py --json out.json

The sequences are the suite's three-view renders (`suite.py`: a small subject 3-5 m away in
plain clothing over a real photograph, cameras with skew and distortion, an occluder in every
other sequence); one and two views are their first one and two cameras, so every row tracks
the same motions. Reported: elbow and wrist mean 3D error (mm) averaged over the sequences,
the worst sequence, how many sequences are within 25 mm on both, the mean image error in view
0 (px), and ms/frame (median over sequences, compilation excluded, reported apart).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import suite

import hjm_jax as hjm


def configurations() -> dict[str, hjm.Settings]:
    default = hjm.Settings()
    return {
        "default": default,
        "views summed": default.replace(view_weighting="none"),
        "refine 3": default.replace(refine_steps=3),
        "refine 5": default.replace(refine_steps=5),
        "views summed + refine 3": default.replace(view_weighting="none", refine_steps=3),
        "motion proposal": default.replace(proposal="motion"),
        "motion without image proposals": default.replace(proposal="motion", image_fraction=0.0),
        "fixed proposal": default.replace(proposal="fixed"),
        "2 layers": default.replace(layers=2),
        "no image proposals": default.replace(image_fraction=0.0),
        "regions at frame 0's size": default.replace(width_with_depth_views=False),
    }


def first_views(seq: hjm.Sequence, count: int) -> hjm.Sequence:
    """The sequence seen by its first `count` cameras only."""
    return dataclasses.replace(
        seq, views=seq.views[:count], cameras=seq.cameras[:count], view_weights=None
    )


def run(paths, settings, count, particles=200, seed=0):
    timed = suite.track_all(
        paths, settings, particles, seed, prepare=lambda seq: first_views(seq, count)
    )
    rows = []
    for path, seq, track in timed.runs:
        e = suite.errors(track.joints, seq)
        rows.append({"sequence": path.name, "px": e["px"], "mm": e["mm"]})
    return rows, timed.ms_per_frame, timed.first_call_s


def summary(rows) -> dict:
    mm = np.array([[r["mm"]["elbow"], r["mm"]["wrist"]] for r in rows])
    px = np.array([[r["px"]["elbow"], r["px"]["wrist"]] for r in rows])
    return {
        "elbow_mm": mm[:, 0].mean(),
        "wrist_mm": mm[:, 1].mean(),
        "worst_mm": mm.max(),
        "within_25": int(np.sum(mm.max(1) <= 25.0)),
        "elbow_px": px[:, 0].mean(),
        "wrist_px": px[:, 1].mean(),
        "n": len(rows),
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    suite.add_arguments(p)
    p.add_argument("--only", help="comma-separated configuration names")
    p.add_argument("--view-counts", default="1,2,3")
    p.add_argument("--tracker-seed", type=int, default=0)
    p.add_argument("--json")
    args = p.parse_args(argv)
    args.views = 3
    paths = suite.from_arguments(args)
    configs = configurations()
    if args.only:
        configs = {k: configs[k] for k in args.only.split(",")}
    counts = [int(c) for c in args.view_counts.split(",")]
    print(
        f"\n{len(paths)} sequences ({', '.join(suite.MOTIONS)} x {args.seeds} seeds), N=200, "
        f"tracker seed {args.tracker_seed}\n"
    )
    print(
        "| views | configuration | elbow mm | wrist mm | worst mm | seqs <= 25 mm | elbow px "
        "| wrist px | ms/frame | first call s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    results = {}
    for count in counts:
        for name, settings in configs.items():
            rows, ms, first = run(paths, settings, count, seed=args.tracker_seed)
            s = summary(rows)
            results[f"{count} views, {name}"] = {"summary": s, "ms_per_frame": ms, "rows": rows}
            print(
                f"| {count} | {name} | {s['elbow_mm']:.1f} | {s['wrist_mm']:.1f} "
                f"| {s['worst_mm']:.0f} | {s['within_25']}/{s['n']} | {s['elbow_px']:.1f} "
                f"| {s['wrist_px']:.1f} | {ms:.2f} | {first:.1f} |",
                flush=True,
            )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()
