"""How well `hjm calibrate` recovers cameras: boards rendered through known cameras (zero
skew, distortion on), calibrated, compared with the truth (`hjm_jax.scenes.board`).

    python benchmarks/calibration.py [--rigs 5] [--views 3] [--frames 30]

Prints, per rig and camera, the largest intrinsic map error over the central 80 % of the
image (px), the pose's rotation (deg) and position (mm) error in the calibration's world,
the RMS reprojection error, and the time calibration took.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from hjm_jax.app.calibrate import calibrate, frame_source
from hjm_jax.scenes.board import Board, board_poses, calibration_errors, rig, write_board_videos


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rigs", type=int, default=5, help="rigs (seeds 0..R-1)")
    p.add_argument("--views", type=int, default=3)
    p.add_argument("--frames", type=int, default=30, help="board poses filmed per rig")
    p.add_argument("--k3", action="store_true", help="estimate k3 too")
    p.add_argument("--supersample", type=int, default=3, help="rendering: samples per pixel side")
    args = p.parse_args()
    board = Board(9, 6, 60.0)
    rows = []
    print("| rig | camera | intrinsics px | rotation deg | position mm | RMS px | frames | s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for seed in range(args.rigs):
        rng = np.random.default_rng(seed)
        cams = rig(args.views, rng)
        poses = board_poses(board, args.frames, rng)
        with tempfile.TemporaryDirectory() as tmp:
            inputs = write_board_videos(Path(tmp), cams, board, poses, args.supersample)
            start = time.perf_counter()
            found, report = calibrate([frame_source(d) for d in inputs], board, k3=args.k3)
            seconds = time.perf_counter() - start
        for i, (e, r) in enumerate(
            zip(calibration_errors(cams, found, board, poses[0]), report, strict=True)
        ):
            rows.append(
                [e["intrinsics_px"], e["rotation_deg"], e["position_mm"], r["reprojection_px"]]
            )
            print(
                f"| {seed} | {i} | {e['intrinsics_px']:.2f} | {e['rotation_deg']:.3f} | "
                f"{e['position_mm']:.2f} | {r['reprojection_px']:.3f} | {r['frames_used']} | "
                f"{seconds:.1f} |"
            )
    a = np.asarray(rows)
    print(
        f"| all | median | {np.median(a[:, 0]):.2f} | {np.median(a[:, 1]):.3f} | "
        f"{np.median(a[:, 2]):.2f} | {np.median(a[:, 3]):.3f} | | |"
    )
    print(
        f"| all | worst | {a[:, 0].max():.2f} | {a[:, 1].max():.3f} | {a[:, 2].max():.2f} | "
        f"{a[:, 3].max():.3f} | | |"
    )


if __name__ == "__main__":
    main()
