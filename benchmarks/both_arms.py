"""Both arms in one run (`arm="both"`) against each arm tracked alone: accuracy per arm and
cost, on real human motion rendered under the conditions of real recordings.

    python benchmarks/both_arms.py --motions ../shared/motions     # motion files of both arms
    python benchmarks/both_arms.py --motions DIR --views 1 --seeds 1 --frames 120

Each motion file (SPEC's form, holding both arms) is rendered like `hjm synth --realistic
--arm both` (a small subject 3-5 m away, plain clothing, a photograph behind); each is then
tracked at the defaults three ways: both arms in one run, the right arm alone, the left arm
alone (tracker seed 0). Errors are mean 3D mm and mean pixels in view 0 over frames 1..T-1,
per joint, and the do-nothing track (the pose of frame 0 held) beside them. Cost: one 64-frame
chunk on the device, the median of 5 warm repeats, both arms against one, side by side.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np
from cost import FRAMES
from run import chunk_timer, machine

import hjm_jax as hjm
from hjm_jax.data.calibration import project_points
from hjm_jax.joints import joint_names
from hjm_jax.scenes.motions import read_motion
from hjm_jax.scenes.synth import synthesise

ROOT = Path("/tmp/hjm-both-arms")


def render(
    path: Path, views: int, seed: int, frames: int, arm: str = "both", keypoints: str | None = None
) -> Path:
    """A realistic sequence of a motion file's `arm` (both arms here; cached by name), with the
    simulated detector's `keypoints` ("csv", "openpose") beside every view if asked."""
    kind = f"-kp{keypoints}" if keypoints else ""
    out = ROOT / f"{path.stem}-{arm}-s{seed}-v{views}-f{frames}{kind}"
    if (out / "truth.csv").is_file():
        return out
    points = {k: v[:frames] for k, v in read_motion(path, arm).items()}
    synthesise(
        points,
        out,
        views=views,
        seed=2000 + seed,
        background="photo",
        arm=arm,
        distance=(3000.0, 5000.0),
        clothing="plain",
        keypoints=keypoints,
    )
    return out


def errors(cam, joints, truth) -> tuple[np.ndarray, np.ndarray]:
    """Per joint mean 3D mm and mean px in `cam` over frames 1.."""
    mm = np.linalg.norm(joints - truth, axis=-1)[1:].mean(0)
    px = np.linalg.norm(project_points(cam, joints)[0] - project_points(cam, truth)[0], axis=-1)
    return mm, px[1:].mean(0)


def cells(mm, px) -> str:
    """Table cells "mm / px" of each joint."""
    return " | ".join(f"{a:.0f} mm {b:.1f} px" for a, b in zip(mm, px, strict=True))


def mean_cells(got) -> str:
    """`cells` of the mean over runs of their (mm, px) errors."""
    return cells(np.mean([g[0] for g in got], 0), np.mean([g[1] for g in got], 0))


def accuracy(folder: Path) -> dict:
    """{"both", "alone", "still"}: (mm (6,), px (6,)) of each way of tracking."""
    seq = hjm.load_sequence(folder, arm="both")
    cam = seq.cameras[0]
    out = {"both": errors(cam, hjm.track(seq).joints, seq.truth)}
    alone = [hjm.track(hjm.load_sequence(folder, arm=a)).joints for a in ("right", "left")]
    out["alone"] = errors(cam, np.concatenate(alone, 1), seq.truth)
    out["still"] = errors(cam, np.broadcast_to(seq.init, seq.truth.shape), seq.truth)
    return out


def cost(folder: Path, repeats: int = 5) -> dict:
    """ms/frame (median, min, max) of one chunk: both arms, and the right arm alone."""
    out = {}
    for arm in ("both", "right"):
        seq = hjm.load_sequence(folder, arm=arm)
        packed = np.concatenate([c[:n] for n, c in seq.packed_chunks(FRAMES)])
        _, once = chunk_timer(seq, packed, "hjm", 200, FRAMES, "tracked", hjm.Settings())
        once()  # compiles
        runs = [1000 * once() / FRAMES for _ in range(repeats)]
        out[arm] = (float(np.median(runs)), min(runs), max(runs))
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--motions", required=True, help="a folder of motion files with both arms")
    p.add_argument("--views", default="1,3", help="view counts, comma-separated")
    p.add_argument("--seeds", type=int, default=1, help="renderings per motion file")
    p.add_argument("--frames", type=int, default=240, help="frames of each motion file")
    p.add_argument("--limit", type=int, default=0, help="motion files (0: all)")
    args = p.parse_args(argv)
    files = sorted(Path(args.motions).glob("*.csv"))[: args.limit or None]
    if not files:
        sys.exit(f"{args.motions}: no motion files")
    print(f"machine: {machine()}")
    names = [n.replace("_", " ") for n in joint_names("both")]
    for views in (int(v) for v in args.views.split(",")):
        print(f"\n{views} view(s), N=200 per joint, the defaults, {args.frames} frames")
        print("| sequence | way | " + " | ".join(names) + " |")
        print("|---|---|" + "---|" * len(names))
        rows = {"both": [], "alone": [], "still": []}
        for path in files:
            for seed in range(args.seeds):
                folder = render(path, views, seed, args.frames)
                for way, (mm, px) in accuracy(folder).items():
                    rows[way].append((mm, px))
                    print(f"| {folder.name} | {way} | {cells(mm, px)} |", flush=True)
        for way, got in rows.items():
            print(f"| mean of {len(got)} | {way} | {mean_cells(got)} |")
        c = cost(render(files[0], views, 0, max(args.frames, FRAMES + 1)))
        (b, bl, bh), (r, rl, rh) = c["both"], c["right"]
        print(
            f"cost, {views} view(s): both arms {b:.2f} [{bl:.2f}, {bh:.2f}] ms/frame, "
            f"one arm {r:.2f} [{rl:.2f}, {rh:.2f}], ratio {b / r:.2f} (jax {jax.__version__})"
        )


if __name__ == "__main__":
    main()
