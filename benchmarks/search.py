"""The search on fast motion: the proposal's shape x image-driven proposals x annealed
layers x the template that follows a travelling body, in one view and three, on fast-motion
families rendered under realistic conditions.

    python benchmarks/search.py                       # 1 and 3 views, 2 seeds per family
    python benchmarks/search.py --views 1 --seeds 3 --tracker-seeds 0,1,2 \
        --only "default,without template drift"
    python benchmarks/search.py --json out.json

Families (60 Hz, 180 frames, `suite.py`'s realistic renders: a small subject 3-5 m away in
plain clothing over a real photograph, skew and distortion, an occluder every other seed):
`jab` (the wrist 100-150 mm between frames at its fastest), `throw`, `walk` (across the view,
the shoulder travels 1.2-1.6 m) and `approach` (the same towards the camera). Each sequence
runs once per tracker seed (rows pooled: one-view runs fail or not by chance, so a single
seed can mislead). Reported per configuration: shoulder, elbow and wrist mean 3D error (mm)
and elbow/wrist image error in view 0 (px) averaged over the runs, the worst run's image
error, the walking shoulder's error in the first camera's image plane over the last 10
frames (mm, after the whole walk; mean and worst over the walks), the do-nothing track (the
initial pose held) beside them, ms/frame (median, compilation excluded) and the first call
(s).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import suite

import hjm_jax as hjm

FAMILIES = ("jab", "throw", "walk", "approach")
WALKS = ("walk", "approach")


def configurations() -> dict[str, tuple[int, hjm.Settings]]:
    """name -> (N per joint, settings): the defaults, each search option changed alone,
    layers traded for particles at about equal time, and twice the particles."""
    d = hjm.Settings()
    return {
        "default": (200, d),
        "without template drift": (200, d.replace(template_drift=0.0)),
        "without the penalty gate": (200, d.replace(penalty_gate=False)),
        "without wide draws": (200, d.replace(wide_fraction=0.0)),
        "wide draws 0.2": (200, d.replace(wide_fraction=0.2)),
        "without the upper arm's edges": (200, suite.without_terms(d, "upper_arm_edges")),
        "regions at frame 0's size": (200, d.replace(width_with_depth_views=False)),
        "fixed proposal": (200, d.replace(proposal="fixed")),
        "fixed proposal + image proposals 0.25 (an earlier default)": (
            200,
            d.replace(proposal="fixed", image_fraction=0.25, template_drift=0.0),
        ),
        "image proposals 0.25": (200, d.replace(image_fraction=0.25)),
        "image proposals 0.5": (200, d.replace(image_fraction=0.5)),
        "2 layers": (200, d.replace(layers=2)),
        "2 layers at N=100 (equal time)": (100, d.replace(layers=2)),
        "N=400 (twice the particles)": (400, d),
    }


def shoulder_in_plane(joints: np.ndarray, seq, last: int = 10) -> float:
    """Mean shoulder error over the last `last` frames in the first camera's image plane
    (its x and y axes), mm."""
    d = (joints[-last:, 0] - seq.truth[-last:, 0]) @ np.asarray(seq.cameras[0].R).T
    return float(np.linalg.norm(d[:, :2], axis=-1).mean())


def run(paths, particles, settings, seeds=(0,)):
    """Rows over every sequence x tracker seed, the median ms/frame and the first call."""
    rows, ms, first = [], [], []
    for seed in seeds:
        timed = suite.track_all(paths, settings, particles, seed)
        rows += _rows(timed)
        ms.append(timed.ms_per_frame)
        first.append(timed.first_call_s)
    return rows, float(np.median(ms)), first[0]


def _rows(timed):
    rows = []
    for path, seq, track in timed.runs:
        e, h = suite.errors(track.joints, seq), suite.errors(suite.hold(seq), seq)
        row = {"sequence": path.name, "px": e["px"], "mm": e["mm"], "hold_mm": h["mm"]}
        if suite.motion_of(path) in WALKS:
            row["shoulder_plane"] = shoulder_in_plane(track.joints, seq)
            row["hold_shoulder_plane"] = shoulder_in_plane(suite.hold(seq), seq)
        rows.append(row)
    return rows


def summary(rows) -> dict:
    mm = np.array([[r["mm"][j] for j in suite.JOINTS] for r in rows])
    hold = np.array([[r["hold_mm"][j] for j in suite.JOINTS] for r in rows])
    px = np.array([[r["px"]["elbow"], r["px"]["wrist"]] for r in rows])
    walks = [r["shoulder_plane"] for r in rows if "shoulder_plane" in r]
    hold_walks = [r["hold_shoulder_plane"] for r in rows if "hold_shoulder_plane" in r]
    return {
        "mm": mm.mean(0).tolist(),
        "hold_mm": hold.mean(0).tolist(),
        "elbow_px": px[:, 0].mean(),
        "wrist_px": px[:, 1].mean(),
        "worst_px": px.max(),
        "over_10px": int(np.sum(px.max(1) > 10)),
        "within_25mm": int(np.sum(mm[:, 1:].max(1) <= 25)),
        "walk_shoulder_plane": max(walks) if walks else float("nan"),
        "mean_walk_shoulder_plane": float(np.mean(walks)) if walks else float("nan"),
        "hold_walk_shoulder_plane": max(hold_walks) if hold_walks else float("nan"),
        "n": len(rows),
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=str(suite.DEFAULT_ROOT), help="the rendered suite's cache")
    p.add_argument("--views", default="1,3", help="view counts, comma-separated")
    p.add_argument("--seeds", type=int, default=2, help="seeds per family")
    p.add_argument("--frames", type=int, default=180)
    p.add_argument(
        "--tracker-seeds", default="0", help="filter seeds, comma-separated (rows pooled)"
    )
    p.add_argument("--only", help="comma-separated configuration names")
    p.add_argument("--json")
    args = p.parse_args(argv)
    configs = configurations()
    if args.only:
        configs = {k: configs[k] for k in args.only.split(",")}
    results = {}
    print(
        "\n| views | configuration | shoulder / elbow / wrist mm | elbow px | wrist px "
        "| worst px | runs > 10 px | runs <= 25 mm | walking shoulder, image plane mm (mean, worst) "
        "| ms/frame | first call s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for views in (int(v) for v in args.views.split(",")):
        paths = suite.build(
            Path(args.data),
            motions=FAMILIES,
            seeds=tuple(range(args.seeds)),
            views=(views,),
            frames=args.frames,
            quiet=True,
        )
        shown_hold = False
        for name, (particles, settings) in configs.items():
            seeds = tuple(int(t) for t in args.tracker_seeds.split(","))
            rows, ms, first = run(paths, particles, settings, seeds)
            s = summary(rows)
            results[f"{views} views, {name}"] = {"summary": s, "ms_per_frame": ms, "rows": rows}
            if not shown_hold:
                shown_hold = True
                print(
                    f"| {views} | do nothing | {' / '.join(f'{v:.0f}' for v in s['hold_mm'])} "
                    f"| | | | | | worst {s['hold_walk_shoulder_plane']:.0f} | | |"
                )
            print(
                f"| {views} | {name} | {' / '.join(f'{v:.0f}' for v in s['mm'])} "
                f"| {s['elbow_px']:.1f} | {s['wrist_px']:.1f} | {s['worst_px']:.1f} "
                f"| {s['over_10px']}/{s['n']} | {s['within_25mm']}/{s['n']} "
                f"| {s['mean_walk_shoulder_plane']:.0f}, {s['walk_shoulder_plane']:.0f} "
                f"| {ms:.2f} | {first:.1f} |",
                flush=True,
            )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()
