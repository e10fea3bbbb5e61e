"""Tuning material shared by the accuracy benchmarks: rendered sequences under the conditions
of real recordings, and the errors every table reports.

A suite is every built-in motion class x several seeds x one or three views, rendered by
`hjm synth --realistic` (a small subject 3-5 m away, plain clothing, a real photograph behind,
an occluder in some sequences, cameras with skew and distortion). Each seed draws its own
motion, look, photograph crop and camera placement. Rendered once into a cache folder.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

import hjm_jax as hjm
from hjm_jax.data.calibration import project_points
from hjm_jax.scenes.motions import built_in
from hjm_jax.scenes.synth import synthesise

MOTIONS = ("gesture", "reach", "throw", "box", "walk")
DEFAULT_ROOT = Path(tempfile.gettempdir()) / "hjm-suite"
JOINTS = ("shoulder", "elbow", "wrist")


def folder_name(motion: str, seed: int, views: int) -> str:
    return f"{motion}-s{seed}-v{views}"


def render(
    root: Path,
    motion: str,
    seed: int,
    views: int,
    frames: int,
    *,
    keypoints: str | None = None,
    render_seed: int = 1000,
) -> Path:
    """One realistic sequence (cached: rendered only if its folder is missing); the scene's
    draws from `render_seed + seed`, with simulated `keypoints` ("csv", "openpose") if asked."""
    out = root / folder_name(motion, seed, views)
    if (out / "truth.csv").is_file():
        return out
    points = built_in(motion, frames, 60.0, seed)
    synthesise(
        points,
        out,
        views=views,
        seed=render_seed + seed,
        background="photo",
        distance=(3000.0, 5000.0),
        clothing="plain",
        occluders=int(seed % 2),  # every other seed has a pole or bar in front
        keypoints=keypoints,
    )
    return out


def build(
    root: Path, motions=MOTIONS, seeds=(0, 1), views=(1,), frames: int = 180, quiet=False
) -> list[Path]:
    """Render (or find cached) every sequence of the suite."""
    root.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    out = [render(root, m, s, v, frames) for v in views for m in motions for s in seeds]
    if not quiet:
        print(f"suite: {len(out)} sequences in {root} ({time.perf_counter() - t0:.0f} s)")
    return out


def add_arguments(p: argparse.ArgumentParser, seeds: int = 3) -> None:
    """The suite's options: cache folder, views, seeds per motion class, frames."""
    p.add_argument("--data", default=str(DEFAULT_ROOT), help="the rendered suite's cache")
    p.add_argument("--views", type=int, default=1)
    p.add_argument("--seeds", type=int, default=seeds, help="seeds per motion class")
    p.add_argument("--frames", type=int, default=180)


def from_arguments(args: argparse.Namespace) -> list[Path]:
    """The suite `add_arguments`'s options describe, rendered or found in its cache."""
    return build(
        Path(args.data), seeds=tuple(range(args.seeds)), views=(args.views,), frames=args.frames
    )


def errors(joints: np.ndarray, seq) -> dict:
    """Mean image error (px, view 0) and mean 3D error (mm) per joint over frames 1..T-1,
    and the per-axis Mean/Std (eqs. 14-15) in the first camera's frame."""
    truth = seq.truth
    cam = seq.cameras[0]
    est, ref = joints[1:], truth[1:]
    px_est, _ = project_points(cam, est)
    px_ref, _ = project_points(cam, ref)
    px = np.linalg.norm(px_est - px_ref, axis=-1).mean(0)
    mm = np.linalg.norm(est - ref, axis=-1).mean(0)
    result = hjm.evaluate(joints, truth, cam)
    names = list(result["camera"])
    axes = {j: result["camera"][n] for j, n in zip(JOINTS, names, strict=True)}
    return {
        "px": dict(zip(JOINTS, px.tolist(), strict=True)),
        "mm": dict(zip(JOINTS, mm.tolist(), strict=True)),
        "axes": axes,
    }


def hold(seq) -> np.ndarray:
    """The do-nothing track: the initial pose held."""
    return np.broadcast_to(seq.truth[:1], seq.truth.shape).copy()


class Timed(NamedTuple):
    """Tracks of a list of sequences and what they cost."""

    runs: list  # (path, sequence, track) per sequence
    ms_per_frame: float  # median over the sequences after the first (which compiles)
    first_call_s: float  # the first sequence's whole call, compilation included


def track_all(paths, settings, particles=200, seed=0, prepare=None) -> Timed:
    """Track every sequence of `paths` (each through `prepare` if given), timing each call."""
    runs, times, first = [], [], float("nan")
    for i, path in enumerate(paths):
        seq = hjm.load_sequence(path)
        if prepare is not None:
            seq = prepare(seq)
        t0 = time.perf_counter()
        track = hjm.track(seq, particles=particles, seed=seed, settings=settings)
        dt = time.perf_counter() - t0
        if i == 0:
            first = dt
        else:
            times.append(1000.0 * dt / seq.num_frames)
        runs.append((path, seq, track))
    return Timed(runs, float(np.median(times)) if times else float("nan"), first)


def without_terms(settings: hjm.Settings, *names: str) -> hjm.Settings:
    """Terms switched off (weight 0: still a reference for the terms that compare with it;
    the tracks are those of the table without them)."""
    return settings.replace(
        terms=tuple(
            t._replace(weight=0.0) if t.name in names else t for t in settings.likelihood.terms
        )
    )


def motion_of(path: Path) -> str:
    return path.name.split("-")[0]
