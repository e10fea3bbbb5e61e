"""One view's depth from the apparent length of the body: how well would the torso's image
size follow a travelling body, before any tracker sees it?

    python benchmarks/depth_cues.py --motions ../shared/motions

For each motion file, rendered as `benchmarks/offline.py` renders it (one view), the right
shoulder's depth z_t in the camera is read from the true 3D points, and estimated from the
image distance r_t between two body points as z_0 r_0 / r_t: the depth frame 0 gave (an init
from the user), scaled by how much nearer the length appears. Four lengths: the right
shoulder to the right hip ("hip"), the shoulders apart ("shoulders"), the neck to the pelvis
("spine"), the shoulders' midpoint to the hips' ("torso"). Each from the true projections
(what the length's foreshortening alone costs: a torso leaning or turning) and from the
simulated detector's output (`hjm_jax.scenes.detector`; r_0 the median of the first ten
frames' detected lengths), followed by an exponential filter of 30 frames as a tracker would
(missed frames hold). Errors are the mean |estimate - z_t| in mm over the frames, beside
holding frame 0's depth (what the one-view tracker does today).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from both_arms import render

from hjm_jax.data.calibration import project_points
from hjm_jax.data.camera_files import load_camera
from hjm_jax.scenes import detector
from hjm_jax.scenes.motions import read_motion

CUES = {
    "hip": (("right_shoulder",), ("right_hip",)),
    "shoulders": (("right_shoulder",), ("left_shoulder",)),
    "spine": (("neck",), ("pelvis",)),
    "torso": (("right_shoulder", "left_shoulder"), ("right_hip", "left_hip")),
}
IN_PLACE = ("gestures", "throwcatch")  # motions whose subject mostly stays in place


def followed(z0: float, lengths: np.ndarray, frames: float = 30.0) -> np.ndarray:
    """Depths z0 r0 / r_t from detected lengths (NaN: missed), each frame's estimate
    followed by an exponential filter of `frames` (a missed frame holds the last)."""
    r0 = np.nanmedian(lengths[:10])
    out = np.empty(len(lengths))
    z = z0
    for t, r in enumerate(lengths):
        if np.isfinite(r) and r > 1.0:
            z += (z0 * r0 / r - z) / frames
        out[t] = z
    return out


def cue_errors(points, camera, rng) -> dict[str, tuple[float, float]]:
    """{cue: (mean |dz| from the true projections, from simulated detections)} and the
    hold's, "hold"."""
    depth = (points["right_shoulder"] @ camera.R.T + camera.t)[:, 2]
    out = {"hold": (float(np.mean(np.abs(depth - depth[0]))),) * 2}
    uv = {k: project_points(camera, v)[0] for k, v in points.items()}
    for cue, (a, b) in CUES.items():
        ua = np.mean([uv[k] for k in a], 0)
        ub = np.mean([uv[k] for k in b], 0)
        r = np.linalg.norm(ua - ub, axis=-1)
        true = depth[0] * r[0] / r
        # The detector's errors on the two ends, as on an arm's first two joints, scaled by
        # the forearm's apparent length (the third joint's offset from the second);
        # outliers, misses and a second person included.
        arm = np.stack([ua, ub, ub + uv["right_wrist"] - uv["right_elbow"]], 1)
        people, subject = detector.simulate(
            np.stack([arm, arm], 1), (640, 480), rng, detector.DetectorModel()
        )
        det = np.stack([p[s][0] for p, s in zip(people, subject, strict=True)])  # (T, 3, 3)
        seen = (det[:, 0, 2] > 0) & (det[:, 1, 2] > 0)
        lengths = np.where(seen, np.linalg.norm(det[:, 0, :2] - det[:, 1, :2], axis=-1), np.nan)
        noisy = followed(depth[0], lengths)
        out[cue] = (float(np.mean(np.abs(true - depth))), float(np.mean(np.abs(noisy - depth))))
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--motions", type=Path, required=True, help="a folder of motion files")
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--seed", type=int, default=0, help="the simulated detector's seed")
    args = ap.parse_args(argv)
    files = sorted(args.motions.glob("*.csv"))
    if not files:
        sys.exit(f"{args.motions}: no motion files")
    rng = np.random.default_rng(args.seed)
    names = ["hold", *CUES]
    print("mean |depth error| of the right shoulder, mm: true projections (detections)")
    print("| motion | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    rows = {}
    for path in files:
        folder = render(path, 1, 0, args.frames, arm="both", keypoints="csv")
        camera = load_camera(folder / "camera.json")
        points = {k: v[: args.frames] for k, v in read_motion(path, "both").items()}
        rows[path.stem] = e = cue_errors(points, camera, rng)
        print(
            f"| {path.stem} | " + " | ".join(f"{e[n][0]:.0f} ({e[n][1]:.0f})" for n in names) + " |"
        )
    for label, keep in (
        ("all", lambda m: True),
        ("gestures, throw-and-catch", lambda m: any(s in m for s in IN_PLACE)),
        ("walks, jogs, boxing", lambda m: not any(s in m for s in IN_PLACE)),
    ):
        sel = [e for m, e in rows.items() if keep(m)]
        if not sel:
            continue
        cells = [
            f"{np.mean([e[n][0] for e in sel]):.0f} ({np.mean([e[n][1] for e in sel]):.0f})"
            for n in names
        ]
        print(f"| mean, {label} ({len(sel)}) | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    sys.exit(main())
