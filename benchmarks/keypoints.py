"""Keypoints as evidence: the HJM filter with keypoints alone, images alone and both, beside
per-frame triangulation of the confident keypoints (DLT) and, where it is installed,
aniposelib's `triangulate_optim` (smoothness and bone-length constraints) on the same
keypoints.

    python benchmarks/keypoints.py                    # 1 and 3 views, 5 motions x 2 seeds
    python benchmarks/keypoints.py --views 3 --seeds 3 --json out.json
    pip install aniposelib        # the peer, a benchmark-only extra (it brings
                                  # opencv-contrib-python: best in a venv of its own)

The sequences are the suite's realistic renders (`suite.py`) with detector-like keypoints
beside every view (`hjm_jax.scenes.detector`: correlated errors growing with image speed,
outliers, left/right swaps for runs of frames, runs of misses, confidence falling with the
error, a second person now and then), written as OpenPose JSON. Reported per method:
shoulder / elbow / wrist mean 3D error (mm) and mean image error in view 0 (px) over the
sequences, the keypoints' own image error, and ms/frame (median, compilation apart).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import suite

import hjm_jax as hjm
from hjm_jax.data.calibration import project_points
from hjm_jax.data.geometry import triangulate

ROOT = suite.DEFAULT_ROOT.parent / "hjm-suite-keypoints"


def render(root: Path, motion: str, seed: int, views: int, frames: int) -> Path:
    """One realistic sequence with OpenPose-style keypoints (cached), scenes of their own."""
    return suite.render(root, motion, seed, views, frames, keypoints="openpose", render_seed=2000)


def keypoints_only(settings: hjm.Settings) -> hjm.Settings:
    """Every image term off: the keypoints, the flexion prior and the dynamics."""
    terms = tuple(
        t if t.kind == "density" or t.region == "flexion" else t._replace(weight=0.0)
        for t in settings.likelihood.terms
    )
    return settings.replace(terms=terms, drift=0.0, template_drift=0.0)


def subject(kp: np.ndarray, camera, previous: np.ndarray) -> np.ndarray:
    """(T, 3, 3) one view's detections `kp` (T, P, 2, 3, 3) of the tracked arm: per frame
    the person (and arm label) nearest the projections of `previous` (T, 3, 3) world poses,
    the baselines' choice."""
    uv, _ = project_points(camera, previous)  # (T, 3, 2)
    seen = kp[..., 2] > 0
    dist = np.linalg.norm(kp[..., :2] - uv[:, None, None], axis=-1)
    mean = np.where(seen, dist, 0.0).sum(-1) / np.maximum(seen.sum(-1), 1)
    mean = np.where(seen.any(-1), mean, np.inf)  # (T, P, 2)
    flat = mean.reshape(len(kp), -1).argmin(1)
    p, a = flat // 2, flat % 2
    return kp[np.arange(len(kp)), p, a]


def dlt(seq: hjm.Sequence, min_conf: float = 0.3) -> np.ndarray:
    """Per-frame triangulation of the confident detections (two views or more), holding the
    last position where fewer see a joint; each frame's person nearest the last result."""
    out = np.empty_like(seq.truth)
    last = seq.init.copy()
    for t in range(seq.num_frames):
        prev = np.broadcast_to(last, (1, 3, 3))
        dets = [
            subject(kp[t : t + 1], cam, prev)[0]
            for kp, cam in zip(seq.keypoints, seq.cameras, strict=True)
        ]
        for j in range(3):
            use = [v for v in range(seq.num_views) if dets[v][j, 2] >= min_conf]
            if len(use) >= 2:
                last[j] = triangulate(
                    [seq.cameras[v] for v in use], [dets[v][j, :2] for v in use], steps=3
                )
        out[t] = last
    return out


def anipose(seq: hjm.Sequence) -> np.ndarray | None:
    """aniposelib's `triangulate_optim` with bone-length constraints on the same keypoints
    (each view's person nearest the DLT track), or None without aniposelib."""
    try:
        from aniposelib.cameras import Camera as ACamera
        from aniposelib.cameras import CameraGroup
    except ImportError:
        return None
    import cv2

    cams = []
    for i, c in enumerate(seq.cameras):
        rvec, _ = cv2.Rodrigues(np.asarray(c.R, np.float64))
        cam = ACamera(
            name=f"cam{i}",
            size=c.size,
            matrix=np.asarray(c.K, np.float64),
            dist=np.asarray(c.dist, np.float64),
            rvec=rvec.ravel(),
            tvec=np.asarray(c.t, np.float64),
        )
        cams.append(cam)
    group = CameraGroup(cams)
    guide = dlt(seq)
    points = np.stack(
        [subject(kp, cam, guide) for kp, cam in zip(seq.keypoints, seq.cameras, strict=True)]
    )  # (V, T, 3, 3)
    uv = np.where(points[..., 2:] > 0.3, points[..., :2], np.nan)
    import jax

    # aniposelib 0.8 turns on JAX's 64-bit mode for the whole process: put it back after.
    was = jax.config.jax_enable_x64
    try:
        out = group.triangulate_optim(
            uv, init_ransac=False, init_progress=False, constraints=[[0, 1], [1, 2]], verbose=False
        )
    finally:
        jax.config.update("jax_enable_x64", was)
    return np.asarray(out)


def image_error(joints: np.ndarray, seq: hjm.Sequence) -> np.ndarray:
    cam = seq.cameras[0]
    a, _ = project_points(cam, joints[1:])
    b, _ = project_points(cam, seq.truth[1:])
    return np.linalg.norm(a - b, axis=-1).mean(0)


def errors(joints: np.ndarray, seq: hjm.Sequence) -> dict:
    mm = np.linalg.norm(joints[1:] - seq.truth[1:], axis=-1).mean(0)
    return {"mm": mm.tolist(), "px": image_error(joints, seq).tolist()}


def own_error(seq: hjm.Sequence) -> float:
    """The keypoints' own mean image error in view 0 (the subject's detections of this arm
    where detected, swaps included)."""
    det = subject(seq.keypoints[0], seq.cameras[0], seq.truth)
    uv, _ = project_points(seq.cameras[0], seq.truth)
    ok = det[..., 2] > 0
    return float(np.linalg.norm(det[..., :2] - uv, axis=-1)[ok].mean())


def run(paths, views: int, settings: hjm.Settings, particles: int) -> dict:
    methods = {
        "HJM, images alone": lambda s: hjm.track(
            s.without_keypoints(), particles, settings=settings
        ),
        "HJM, keypoints alone": lambda s: hjm.track(
            s, particles, settings=keypoints_only(settings)
        ),
        "HJM, both, forward only": lambda s: hjm.track(
            s, particles, settings=settings, smooth=False
        ),
        "HJM, both (the defaults: smoothed)": lambda s: hjm.track(s, particles, settings=settings),
    }
    rows = {name: [] for name in methods}
    times = {name: [] for name in methods}
    first = {}
    extra = {"DLT per frame": [], "aniposelib triangulate_optim": [], "keypoints' own": []}
    for i, path in enumerate(paths):
        seq = hjm.load_sequence(path)
        for name, method in methods.items():
            t0 = time.perf_counter()
            track = method(seq)
            dt = time.perf_counter() - t0
            if i == 0:
                first[name] = dt
            else:
                times[name].append(1000.0 * dt / seq.num_frames)
            rows[name].append(errors(track.joints, seq))
        extra["keypoints' own"].append(own_error(seq))
        if views > 1:
            extra["DLT per frame"].append(errors(dlt(seq), seq))
            peer = anipose(seq)
            if peer is not None:
                extra["aniposelib triangulate_optim"].append(errors(peer, seq))
    out = {}
    for name, r in {
        **rows,
        "DLT per frame": extra["DLT per frame"],
        "aniposelib triangulate_optim": extra["aniposelib triangulate_optim"],
    }.items():
        if not r:
            continue
        out[name] = {
            "mm": np.mean([x["mm"] for x in r], 0).round(1).tolist(),
            "px": np.mean([x["px"] for x in r], 0).round(1).tolist(),
            "worst_wrist_mm": round(float(max(x["mm"][2] for x in r)), 1),
        }
        if name in times:
            out[name]["ms_per_frame"] = (
                round(float(np.median(times[name])), 2) if times[name] else None
            )
            out[name]["first_call_s"] = round(first[name], 1)
    hold = [errors(suite.hold(hjm.load_sequence(p)), hjm.load_sequence(p)) for p in paths]
    out["do-nothing"] = {
        "mm": np.mean([x["mm"] for x in hold], 0).round(1).tolist(),
        "px": np.mean([x["px"] for x in hold], 0).round(1).tolist(),
    }
    out["keypoints' own px (view 0)"] = round(float(np.mean(extra["keypoints' own"])), 1)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(ROOT), help="the rendered sequences' cache")
    p.add_argument("--views", type=int, nargs="+", default=[1, 3])
    p.add_argument("--seeds", type=int, default=2, help="seeds per motion class")
    p.add_argument("--motions", default=",".join(suite.MOTIONS))
    p.add_argument("--frames", type=int, default=180)
    p.add_argument("--particles", type=int, default=200)
    p.add_argument("--config", help="a settings file (default: the defaults)")
    p.add_argument("--json", help="write the results here too")
    args = p.parse_args()
    settings = hjm.Settings()
    if args.config:
        from hjm_jax.settings_file import load_settings

        settings = load_settings(args.config)
    results = {}
    for views in args.views:
        root = Path(args.data)
        root.mkdir(parents=True, exist_ok=True)
        paths = [
            render(root, m, s, views, args.frames)
            for m in args.motions.split(",")
            for s in range(args.seeds)
        ]
        res = run(paths, views, settings, args.particles)
        results[f"{views} view(s)"] = res
        print(f"\n{views} view(s), {len(paths)} sequences, N={args.particles}")
        print(f"{'method':<32}{'mm s/e/w':>24}{'px s/e/w':>22}{'worst wrist':>13}{'ms/frame':>10}")
        for name, r in res.items():
            if not isinstance(r, dict):
                print(f"{name:<32}{r:>24}")
                continue
            mm = "/".join(f"{v:.0f}" for v in r["mm"])
            px = "/".join(f"{v:.1f}" for v in r["px"])
            worst = r.get("worst_wrist_mm", "")
            ms = r.get("ms_per_frame", "")
            print(f"{name:<32}{mm:>24}{px:>22}{worst!s:>13}{ms!s:>10}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
