"""`hjm demo`: the whole thing on an embedded default, with nothing given and no network.

Renders a built-in motion, tracks it with the HJM filter at the defaults, evaluates it and
writes the sequence, the track, an overlay video and an error plot into one folder.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from hjm_jax.data.files import check_output_folder
from hjm_jax.errors import InputError

DEMO_MOTION = "reach"
DEMO_FRAMES = 200
DEMO_FPS = 60.0
# The seed's Table 1, N = 200 per joint (400 particles in all, shoulder fixed): wrist Mean/Std.
SEED_TABLE1_WRIST = {"x": (15.59, 13.56), "y": (14.64, 13.01), "z": (11.10, 11.15)}
OUTPUTS = ("sequence", "track.csv", "overlay.mp4", "error.png", "info.json")


def prepare(out: Path) -> None:
    """The demo folder: created, or an earlier demo's files replaced (nothing else touched)."""
    check_output_folder(out)
    seq = out / "sequence"
    if seq.exists() and not (seq / "init.json").exists():
        raise InputError(
            f"--out {out}: holds a 'sequence' that is not a sequence folder; refusing to replace it"
        )
    out.mkdir(parents=True, exist_ok=True)


def error_plot(path: Path, track, truth, baseline) -> None:
    """Per-frame 3D error of elbow and wrist (and the do-nothing track's wrist), as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hjm_jax.data.files import atomic_path

    err = np.linalg.norm(track.joints - truth, axis=-1)
    still = np.linalg.norm(baseline - truth, axis=-1)
    fig, ax = plt.subplots(figsize=(7, 3.2), dpi=100)
    ax.plot(err[:, 2], label="wrist (HJM filter)", color="tab:red")
    ax.plot(err[:, 1], label="elbow (HJM filter)", color="tab:blue")
    if track.root == "tracked":
        ax.plot(err[:, 0], label="shoulder (HJM filter)", color="tab:green", lw=0.8)
    ax.plot(still[:, 2], label="wrist, do-nothing track", color="grey", ls="--", lw=0.8)
    ax.set_xlabel("frame")
    ax.set_ylabel("3D error (mm)")
    ax.set_ylim(bottom=0)
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path, ".png") as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def run(
    out: str = "hjm-demo", *, frames: int = DEMO_FRAMES, motion: str = DEMO_MOTION, log=print
) -> dict:
    """Run the demo into `out`; returns the summary it prints."""
    from hjm_jax.app.overlay import write_overlay
    from hjm_jax.data.evaluation import evaluate
    from hjm_jax.data.sequence import load_sequence
    from hjm_jax.scenes import motions, synth
    from hjm_jax.tracking.api import track

    out = Path(out)
    prepare(out)
    t0 = time.perf_counter()
    points = motions.built_in(motion, frames, DEMO_FPS, seed=0)
    seq_dir = synth.synthesise(points, out / "sequence", seed=0, fps=DEMO_FPS)
    t_synth = time.perf_counter() - t0
    seq = load_sequence(seq_dir)
    t0 = time.perf_counter()
    first = track(seq)  # compiles
    t_first = time.perf_counter() - t0
    result = track(seq)  # the same run again, compiled: the steady cost
    assert np.array_equal(first.joints, result.joints)
    ms = 1000.0 * result.timing["filter_s"] / (seq.num_frames - 1)
    result.save(out / "track.csv")
    result.save_info(out / "info.json")
    write_overlay(out / "overlay.mp4", seq, result, fps=DEMO_FPS / 2)
    baseline = np.broadcast_to(seq.init, seq.truth.shape)
    error_plot(out / "error.png", result, seq.truth, baseline)
    ev = evaluate(result, seq.truth, seq.cameras[0])
    still = evaluate(baseline, seq.truth)
    summary = {
        "motion": motion,
        "frames": seq.num_frames,
        "ms_per_frame": ms,
        "first_call_s": t_first,
        "synth_s": t_synth,
        "evaluation": ev,
        "do_nothing": still,
    }
    log(format_summary(summary))
    for name in OUTPUTS:
        log(f"  {out / name}")
    return summary


def format_summary(s: dict) -> str:
    ev, still = s["evaluation"], s["do_nothing"]
    head = ("joint", "axis", "Mean mm", "Std mm", "do-nothing", "seed Table 1")
    row = "  {:<7}{:<5}{:>9}{:>8}{:>12}{:>14}"
    lines = [
        f"hjm demo: '{s['motion']}' motion, {s['frames']} frames at 640x480, HJM filter, "
        f"N=200 per joint, shoulder tracked",
        f"  {s['ms_per_frame']:.2f} ms/frame (first call with compilation "
        f"{s['first_call_s']:.1f} s; rendering {s['synth_s']:.1f} s)",
        "",
        row.format(*head),
    ]
    for joint in ("wrist", "elbow"):
        r, b = ev[f"right_{joint}"], still[f"right_{joint}"]
        for a, axis in enumerate("xyz"):
            seed = SEED_TABLE1_WRIST[axis] if joint == "wrist" else None
            seed_txt = f"{seed[0]:.2f}/{seed[1]:.2f}" if seed else ""
            m, sd, base = (f"{v:.2f}" for v in (r["mean"][a], r["std"][a], b["mean"][a]))
            lines.append(row.format(joint, axis, m, sd, base, seed_txt))
        lines.append(row.format(joint, "3d", f"{r['mean_3d']:.2f}", "", f"{b['mean_3d']:.2f}", ""))
    lines.append(
        "  (seed Table 1: HumanEva video, 400 particles, shoulder fixed; comparable in kind only)"
    )
    lines.append("wrote:")
    return "\n".join(lines)
