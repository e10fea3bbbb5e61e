"""Reproduce the seed's Tables 1-3 on rendered sequences: ms/frame of the HJM filter against the
naive filter, their accuracy, scaling with N, and long sequences.

    python benchmarks/run.py            # the full run (about 15 minutes on 2 cores)
    python benchmarks/run.py --quick    # a few minutes
    python benchmarks/run.py --json results.json --plot scaling.png

Timing: both filters run on the same frames, already decoded and on the device, in one
process; the first call (compilation) is timed apart and excluded; each figure is the median
of several repeats, with min and max beside it. Decoding is timed apart. The root is fixed
(K = 2), the seed's setting, unless said otherwise.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import hjm_jax as hjm
from hjm_jax.arm import projection
from hjm_jax.scenes.motions import built_in
from hjm_jax.scenes.synth import synthesise
from hjm_jax.tracking import programs
from hjm_jax.tracking.options import resolve
from hjm_jax.tracking.stream import tracks_torso

SEED_TABLE2 = {200: (3029, 14653), 150: (2066, 8650), 100: (1882, 5253), 50: (878, 2830)}
SEED_TABLE3_WRIST = {  # N: {axis: (HJM mean, std, standard PF mean, std)}
    200: {
        "x": (15.59, 13.56, 14.60, 13.27),
        "y": (14.64, 13.01, 12.00, 10.81),
        "z": (11.10, 11.15, 13.79, 12.44),
    },
    150: {
        "x": (14.89, 12.94, 15.55, 13.60),
        "y": (14.87, 12.93, 12.18, 10.81),
        "z": (11.35, 11.93, 13.09, 11.77),
    },
    100: {
        "x": (14.33, 12.78, 14.41, 12.71),
        "y": (13.37, 12.07, 12.01, 10.89),
        "z": (10.59, 10.83, 13.61, 12.60),
    },
    50: {
        "x": (15.84, 13.21, 15.06, 13.26),
        "y": (14.17, 12.20, 12.36, 11.14),
        "z": (11.65, 11.34, 14.20, 12.57),
    },
}


def machine() -> dict:
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import os

    return {
        "date": time.strftime("%Y-%m-%d"),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "jax": jax.__version__,
        "python": platform.python_version(),
    }


def make_sequence(folder: Path, motion: str, frames: int, seed: int) -> hjm.Sequence:
    synthesise(built_in(motion, frames, 60.0, seed), folder, seed=seed)
    return hjm.load_sequence(folder)


def decode(seq: hjm.Sequence) -> tuple[np.ndarray, float]:
    """All frames packed in memory, and the decoding cost in ms/frame."""
    t0 = time.perf_counter()
    chunks = [c[:n] for n, c in seq.packed_chunks(64)]
    ms = 1000 * (time.perf_counter() - t0) / seq.num_frames
    return np.concatenate(chunks), ms


# The seed's tables are reproduced with the seed's filter (its likelihood and estimate);
# `--defaults` runs them with this project's defaults instead.
SETTINGS = {"paper": hjm.Settings.paper(), "default": hjm.Settings()}
USE = {"settings": SETTINGS["paper"]}


def chunk_timer(seq, packed, method, n, frames, root="fixed", settings=None):
    """(start s, once): the start program's first call (compilation included) timed, and a
    function timing one chunk of `frames` frames from the same initial state each call (the
    first call compiles). A sequence of both arms runs the two-arm program, one with
    keypoints the program that scores them."""
    settings = settings if settings is not None else USE["settings"]
    options = resolve(n, method, root, settings=settings, views=seq.num_views)
    arms = 2 if seq.arm == "both" else 1
    torso = tracks_torso(seq, options)
    keypoints = seq.has_keypoints
    static = programs.Static(
        options.settings.static(),
        method,
        options.chain,
        n,
        keypoints=keypoints,
        arms=arms,
        torso=torso,
    )
    t0 = time.perf_counter()
    scene, state0 = programs.start_jit(
        jnp.asarray(packed[0]),
        projection.stack(seq.cameras),
        projection.on_device(seq.init),
        projection.on_device(seq.view_weights),
        options.settings.traced(),
        torso=tuple(map(projection.on_device, seq.torso_points())) if torso else None,
        static=static,
    )
    jax.block_until_ready(state0)
    start_s = time.perf_counter() - t0
    chunk = jnp.asarray(packed[1 : 1 + frames])
    detections = jnp.asarray(seq.keypoint_chunk(1, frames)) if keypoints else None
    ts = jnp.arange(1, 1 + frames, dtype=jnp.int32)
    valid = jnp.ones(frames, bool)
    key = jax.random.PRNGKey(0)

    def once():
        state = jax.tree.map(jnp.copy, state0)
        jax.block_until_ready(state)
        t0 = time.perf_counter()
        out = programs.run_chunk_jit(key, state, chunk, detections, ts, valid, scene, static=static)
        jax.block_until_ready(out)
        return time.perf_counter() - t0

    return start_s, once


def time_filter(seq, packed, method, n, repeats, frames, root="fixed", settings=None):
    """(compile s, [ms/frame per repeat]) of one chunk of `frames` frames on the device."""
    _, once = chunk_timer(seq, packed, method, n, frames, root, settings)
    compile_s = once()  # includes compilation
    return compile_s, [1000 * once() / frames for _ in range(repeats)]


def accuracy(seq, method, n, seeds, root="fixed"):
    """Per joint and axis Mean/Std (eqs. 14-15) averaged over seeds, and the 3D means."""
    runs = [
        hjm.evaluate(
            hjm.track(seq, particles=n, method=method, root=root, seed=s, settings=USE["settings"]),
            seq.truth,
        )
        for s in seeds
    ]
    out = {}
    for joint in ("right_elbow", "right_wrist"):
        out[joint] = {
            "mean": np.mean([r[joint]["mean"] for r in runs], 0).tolist(),
            "std": np.mean([r[joint]["std"] for r in runs], 0).tolist(),
            "mean_3d": float(np.mean([r[joint]["mean_3d"] for r in runs])),
            "mean_3d_per_seed": [r[joint]["mean_3d"] for r in runs],
        }
    return out


def long_run(frames: int) -> dict:
    """ms/frame and peak RSS of tracking a `frames`-frame stream, in a fresh process."""
    code = f"""
import json, resource, time, sys
sys.path.insert(0, {str(Path(__file__).parent)!r})
from long_stream import looping_sequence
import hjm_jax as hjm
seq = looping_sequence({frames})
hjm.track(seq, particles=200, root="fixed")  # compile on the same shapes
t0 = time.perf_counter()
track = hjm.track(seq, particles=200, root="fixed")
dt = time.perf_counter() - t0
print(json.dumps({{"frames": {frames}, "ms_per_frame": 1000 * dt / {frames},
    "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def fmt(values):
    return f"{np.median(values):.3f} [{np.min(values):.3f}, {np.max(values):.3f}]"


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer sizes, frames, seeds and repeats")
    p.add_argument("--smoke", action="store_true", help="tiny sizes: checks the script runs")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--plot", help="write the scaling plot (PNG) here")
    p.add_argument(
        "--defaults",
        action="store_true",
        help="this project's default likelihood and search instead of the seed's",
    )
    args = p.parse_args(argv)
    USE["settings"] = SETTINGS["default" if args.defaults else "paper"]
    if args.smoke:
        sizes, frames, timed, repeats, seeds, motion = [4], 12, 4, 1, [0], "gesture"
        scaling_hjm, scaling_naive, long_lengths = [4], [4], []
    elif args.quick:
        sizes, frames, timed, repeats, seeds, motion = [50, 200], 120, 32, 3, [0, 1], "reach"
        scaling_hjm, scaling_naive, long_lengths = [25, 50, 100, 200, 400], [25, 50, 100], [1000]
    else:
        sizes, frames, timed, repeats, seeds, motion = (
            [50, 100, 150, 200],
            300,
            32,
            5,
            [0, 1, 2],
            "reach",
        )
        scaling_hjm, scaling_naive = [25, 50, 100, 200, 400, 800], [25, 50, 100, 150, 200]
        long_lengths = [1000, 5000, 20000]
    results: dict = {"machine": machine(), "motion": motion, "frames": frames}
    with tempfile.TemporaryDirectory() as tmp:
        seq = make_sequence(Path(tmp) / "seq", motion, frames, seed=0)
        packed, decode_ms = decode(seq)
        results["decode_ms_per_frame"] = decode_ms
        rows = []
        for n in sizes:
            c_h, hjm_ms = time_filter(seq, packed, "hjm", n, repeats, timed)
            c_n, naive_ms = time_filter(seq, packed, "naive", n, repeats, timed)
            ratio = [b / a for a, b in zip(hjm_ms, naive_ms, strict=True)]
            rows.append(
                {
                    "N": n,
                    "hjm_ms": hjm_ms,
                    "naive_ms": naive_ms,
                    "ratio": ratio,
                    "hjm_compile_s": c_h,
                    "naive_compile_s": c_n,
                }
            )
            print(
                f"timed N={n}: HJM {fmt(hjm_ms)} ms, naive {fmt(naive_ms)} ms",
                file=sys.stderr,
                flush=True,
            )
        results["table2"] = rows
        c_t, tracked_ms = time_filter(
            seq, packed, "hjm", 200 if not args.smoke else 8, repeats, timed, root="tracked"
        )
        results["hjm_tracked_root"] = {
            "N": 200 if not args.smoke else 8,
            "ms": tracked_ms,
            "compile_s": c_t,
        }
        acc = []
        still = hjm.evaluate(np.broadcast_to(seq.init, seq.truth.shape), seq.truth)
        for n in sizes:
            acc.append(
                {
                    "N": n,
                    "hjm": accuracy(seq, "hjm", n, seeds),
                    "naive": accuracy(seq, "naive", n, seeds),
                }
            )
            print(f"accuracy N={n} done", file=sys.stderr, flush=True)
        results["table3"] = acc
        results["do_nothing"] = {j: still[j] for j in ("right_elbow", "right_wrist")}
        scaling = {"hjm": {}, "naive": {}}
        for n in scaling_hjm:
            scaling["hjm"][n] = float(
                np.median(time_filter(seq, packed, "hjm", n, repeats, timed)[1])
            )
        for n in scaling_naive:
            scaling["naive"][n] = float(
                np.median(time_filter(seq, packed, "naive", n, max(1, repeats - 2), 8)[1])
            )
        results["scaling"] = scaling
    results["long"] = [long_run(n) for n in long_lengths]
    report(results)
    if args.plot:
        plot(results, args.plot)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
    return results


def report(r: dict) -> None:
    m = r["machine"]
    print(f"# hjm_jax benchmark — {m['date']}, {m['cpu']}, {m['cores']} cores, jax {m['jax']}\n")
    print(f"Sequence: built-in '{r['motion']}', {r['frames']} frames, 640x480, root fixed (K = 2).")
    print(f"Decoding (timed apart): {r['decode_ms_per_frame']:.2f} ms/frame.\n")
    print("## Table 2: time per frame (median [min, max] ms, compilation excluded)\n")
    print(
        "| N per joint | HJM ms/frame | naive ms/frame (N^2 particles) | naive / HJM | compile s (HJM, naive) | seed HJM / PF ms |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    for row in r["table2"]:
        seed = SEED_TABLE2.get(row["N"])
        seed_txt = f"{seed[0]} / {seed[1]}" if seed else ""
        print(
            f"| {row['N']} | {fmt(row['hjm_ms'])} | {fmt(row['naive_ms'])} ({row['N'] ** 2}) | "
            f"{np.median(row['ratio']):.0f}x | {row['hjm_compile_s']:.1f}, {row['naive_compile_s']:.1f} | {seed_txt} |"
        )
    t = r["hjm_tracked_root"]
    print(
        f"\nHJM filter with the shoulder tracked (K = 3), N = {t['N']}: {fmt(t['ms'])} ms/frame.\n"
    )
    print("## Tables 1 and 3: error (mm), Mean / Std per axis, averaged over seeds\n")
    print("| N | joint | axis | HJM | naive | do-nothing | seed HJM | seed PF |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for row in r["table3"]:
        for joint in ("right_wrist", "right_elbow"):
            for a, axis in enumerate("xyz"):
                h, nv, d = row["hjm"][joint], row["naive"][joint], r["do_nothing"][joint]
                seed = (
                    SEED_TABLE3_WRIST.get(row["N"], {}).get(axis)
                    if joint == "right_wrist"
                    else None
                )
                s1 = f"{seed[0]:.2f} / {seed[1]:.2f}" if seed else ""
                s2 = f"{seed[2]:.2f} / {seed[3]:.2f}" if seed else ""
                print(
                    f"| {row['N']} | {joint[6:]} | {axis} | {h['mean'][a]:.2f} / {h['std'][a]:.2f} | "
                    f"{nv['mean'][a]:.2f} / {nv['std'][a]:.2f} | {d['mean'][a]:.2f} / {d['std'][a]:.2f} | {s1} | {s2} |"
                )
            print(
                f"| {row['N']} | {joint[6:]} | 3D | {row['hjm'][joint]['mean_3d']:.2f} | "
                f"{row['naive'][joint]['mean_3d']:.2f} | {r['do_nothing'][joint]['mean_3d']:.2f} | | |"
            )
    print("\n## Scaling: median ms/frame by N per joint\n")
    print(
        "| N | "
        + " | ".join(
            str(n)
            for n in sorted({*map(int, r["scaling"]["hjm"]), *map(int, r["scaling"]["naive"])})
        )
        + " |"
    )
    ns = sorted({*map(int, r["scaling"]["hjm"]), *map(int, r["scaling"]["naive"])})
    print("| --- |" + " --- |" * len(ns))
    for method in ("hjm", "naive"):
        vals = {int(k): v for k, v in r["scaling"][method].items()}
        print(
            f"| {method} | " + " | ".join(f"{vals[n]:.3f}" if n in vals else "" for n in ns) + " |"
        )
    if r["long"]:
        print("\n## Long sequences (HJM, N = 200, root fixed, frames streamed)\n")
        print("| frames | ms/frame (decoding included) | peak RSS MB |")
        print("| --- | --- | --- |")
        for row in r["long"]:
            print(f"| {row['frames']} | {row['ms_per_frame']:.2f} | {row['peak_rss_mb']:.0f} |")


def plot(r: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.6), dpi=100)
    for method, style in (("hjm", "o-"), ("naive", "s-")):
        pts = sorted((int(k), v) for k, v in r["scaling"][method].items())
        ax.loglog([p[0] for p in pts], [p[1] for p in pts], style, label=f"{method} filter")
    ax.set_xlabel("N particles per joint")
    ax.set_ylabel("ms / frame")
    ax.set_title("Cost per frame, root fixed (K = 2)")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
    main()
