"""Ablation of the likelihood (and estimate): the seed paper's filter, each addition alone,
every addition but one, and the defaults, over the realistic suite (every motion class x
several seeds, real photographs behind a small subject in plain clothing, cameras with skew
and distortion, occluders in every other sequence).

    python benchmarks/ablation.py                 # one view, 3 seeds per motion
    python benchmarks/ablation.py --views 3 --seeds 2
    python benchmarks/ablation.py --only paper,default --json out.json

Reported per configuration: wrist and elbow mean image error (px, view 0) averaged over the
sequences, the worst sequence, the mean 3D error, its ratio to the do-nothing track (the
initial pose held; the median and the worst sequence), the spread over seeds (std of the
per-sequence wrist px), and ms/frame (median over sequences, compilation excluded).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import suite

import hjm_jax as hjm
from hjm_jax.settings import SEED_TERMS, TERMS


def _with(settings, *names):
    return settings.replace(terms=settings.likelihood.terms + tuple(TERMS[n] for n in names))


def configurations() -> dict[str, hjm.Settings]:
    """name -> settings. "+x": the paper's filter plus x; "-x": the defaults without x;
    "default +x": the defaults plus a term or option left out of them."""
    paper = hjm.Settings.paper()
    default = hjm.Settings()
    seed_forearm = SEED_TERMS[2]
    out = {"paper": paper}
    out["+mode estimate"] = paper.replace(estimator="mode")
    out["+measured width"] = paper.replace(measure_width=True, limb_fill=default.regions.limb_fill)
    out["+shoulder_template"] = _with(
        suite.without_terms(paper, "shoulder_patch"), "shoulder_template"
    )
    out["+forearm in the elbow's factor"] = paper.replace(
        terms=tuple(TERMS["forearm"] if t == seed_forearm else t for t in paper.likelihood.terms)
    )
    for name in ("elbow_disc", "hand_disc", "forearm_beyond", "flexion"):
        out[f"+{name}"] = _with(paper, name)
    out["+hand_disc +image proposals"] = _with(paper, "hand_disc").replace(image_fraction=0.25)
    out["+3 annealed layers"] = paper.replace(layers=3)
    out["default"] = default
    out["-mode estimate"] = default.replace(estimator="mean")
    out["-measured width"] = default.replace(measure_width=False, limb_fill=1.0)
    out["-template drift"] = default.replace(template_drift=0.0)
    out["-penalty gate"] = default.replace(penalty_gate=False)
    out["default +image proposals"] = default.replace(image_fraction=0.25)
    for t in default.likelihood.terms:
        out[f"-{t.name}"] = suite.without_terms(default, t.name)
    out["-forearm in the elbow's factor"] = default.replace(
        terms=tuple(seed_forearm if t.name == "forearm" else t for t in default.likelihood.terms)
    )
    out["default +shoulder_patch"] = _with(default, "shoulder_patch")
    in_default = {t.name for t in default.likelihood.terms}
    for name in ("upper_arm_edges",):
        if name not in in_default:
            out[f"default +{name}"] = _with(default, name)
    out["-drift"] = default.replace(drift=0.0)
    out["default, drift 0.1"] = default.replace(drift=0.1)
    out["default +2 layers"] = default.replace(layers=2)
    out["default +3 layers"] = default.replace(layers=3)
    return out


def equal_time() -> dict[str, tuple[int, hjm.Settings]]:
    """Layers traded for particles at about equal time: (N, settings)."""
    default = hjm.Settings()
    return {
        "N=200, 1 layer (default)": (200, default),
        "N=100, 2 layers": (100, default.replace(layers=2)),
        "N=70, 3 layers": (70, default.replace(layers=3)),
    }


def run(paths, settings, seed=0, particles=200):
    timed = suite.track_all(paths, settings, particles=particles, seed=seed)
    rows = []
    for path, seq, track in timed.runs:
        e, h = suite.errors(track.joints, seq), suite.errors(suite.hold(seq), seq)
        rows.append(
            {
                "sequence": path.name,
                "motion": suite.motion_of(path),
                "px": e["px"],
                "mm": e["mm"],
                "hold_px": h["px"],
                "hold_mm": h["mm"],
                "axes": e["axes"],
            }
        )
    return rows, timed.ms_per_frame


def summary(rows) -> dict:
    px = np.array([[r["px"]["elbow"], r["px"]["wrist"]] for r in rows])
    mm = np.array([[r["mm"]["elbow"], r["mm"]["wrist"]] for r in rows])
    hold = np.array([[r["hold_mm"]["elbow"], r["hold_mm"]["wrist"]] for r in rows])
    ratio = mm / hold
    return {
        "elbow_px": px[:, 0].mean(),
        "wrist_px": px[:, 1].mean(),
        "worst_px": px.max(),
        "over_10px": int(np.sum(px.max(1) > 10)),
        "elbow_mm": mm[:, 0].mean(),
        "wrist_mm": mm[:, 1].mean(),
        "ratio_median": float(np.median(ratio.max(1))),
        "ratio_worst": float(ratio.max()),
        "under_0.8": int(np.sum(ratio.max(1) < 0.8)),
        "wrist_px_std": px[:, 1].std(),
        "n": len(rows),
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    suite.add_arguments(p)
    p.add_argument("--only", help="comma-separated configuration names")
    p.add_argument("--json")
    p.add_argument("--equal-time", action="store_true", help="layers against particles")
    args = p.parse_args(argv)
    paths = suite.from_arguments(args)
    if args.equal_time:
        configs = equal_time()
    else:
        configs = {k: (200, v) for k, v in configurations().items()}
    if args.only:
        configs = {k: configs[k] for k in args.only.split(",")}
    hold = None
    results = {}
    print(
        f"\n{args.views} view(s), {len(paths)} sequences ({', '.join(suite.MOTIONS)} x "
        f"{args.seeds} seeds), N=200 unless said, root tracked\n"
    )
    print(
        "| configuration | elbow px | wrist px | worst px | seqs > 10 px | elbow mm | wrist mm "
        "| 3D / hold (median, worst) | seqs < 0.8 | wrist px std | ms/frame |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, (particles, settings) in configs.items():
        rows, ms = run(paths, settings, particles=particles)
        s = summary(rows)
        results[name] = {"summary": s, "ms_per_frame": ms, "rows": rows}
        if hold is None:
            hold = rows
            hp = np.array([[r["hold_px"]["elbow"], r["hold_px"]["wrist"]] for r in rows])
            hm = np.array([[r["hold_mm"]["elbow"], r["hold_mm"]["wrist"]] for r in rows])
            print(
                f"| do nothing | {hp[:, 0].mean():.1f} | {hp[:, 1].mean():.1f} | {hp.max():.1f} "
                f"| {int(np.sum(hp.max(1) > 10))} | {hm[:, 0].mean():.0f} | {hm[:, 1].mean():.0f} "
                "| 1, 1 | 0 | | |"
            )
        print(
            f"| {name} | {s['elbow_px']:.1f} | {s['wrist_px']:.1f} | {s['worst_px']:.1f} "
            f"| {s['over_10px']}/{s['n']} | {s['elbow_mm']:.0f} | {s['wrist_mm']:.0f} "
            f"| {s['ratio_median']:.2f}, {s['ratio_worst']:.2f} | {s['under_0.8']}/{s['n']} "
            f"| {s['wrist_px_std']:.1f} | {ms:.2f} |",
            flush=True,
        )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()
