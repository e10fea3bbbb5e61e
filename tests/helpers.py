"""Shared test helpers: reference cameras, a compile counter, a small rendered sequence."""

from __future__ import annotations

import collections
import contextlib
import ctypes
import os
import select
import time
from pathlib import Path

import jax
import numpy as np

from hjm_jax.data.calibration import Camera, camera_from_dict, rodrigues

SPEC_CAMERA = {
    "width": 640,
    "height": 480,
    "K": [[1000.0, 0.0, 320.0], [0.0, 1000.0, 240.0], [0.0, 0.0, 1.0]],
    "dist": [0.0, 0.0, 0.0, 0.0, 0.0],
    "R": [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]],
    "t": [0.0, 1300.0, 3500.0],
}
# A frontal view turned upside-up: +z world is up in the image.
FRONT = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def random_camera(rng: np.random.Generator, skew: float = 0.0, distortion: bool = True) -> Camera:
    """A camera looking at the origin region from ~3.5 m, slightly rotated, with distortion."""
    R = rodrigues(rng.normal(0, 0.15, 3)) @ FRONT
    f = rng.uniform(600, 1400)
    dist = [
        rng.normal(0, 0.15),
        rng.normal(0, 0.1),
        rng.normal(0, 0.002),
        rng.normal(0, 0.002),
        rng.normal(0, 0.02),
    ]
    return camera_from_dict(
        {
            "width": 640,
            "height": 480,
            "K": [
                [f, skew, rng.uniform(300, 340)],
                [0, f * rng.uniform(0.98, 1.02), rng.uniform(220, 260)],
                [0, 0, 1],
            ],
            "dist": dist if distortion else [0.0] * 5,
            "R": R.tolist(),
            "t": [rng.normal(0, 50), 1300 + rng.normal(0, 50), 3500 + rng.normal(0, 200)],
        }
    )


@contextlib.contextmanager
def program_events():
    """Per program name, how often it was lowered ("lower"), compiled by XLA ("compile") and
    loaded from the persistent compilation cache ("loaded", by the name "": the event names
    none) inside the block: `with program_events() as ev: ...; ev["lower"]["jit(run_chunk)"]`.
    Lowering always precedes a compilation or a load, so a program asked for twice with
    different argument shapes is lowered twice."""
    events = {"lower": collections.Counter(), "compile": collections.Counter()}
    events["loaded"] = collections.Counter()
    names = {
        "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
        "/jax/core/compile/backend_compile_duration": "compile",
    }

    def timed(event, duration, **kwargs):
        if event in names:
            events[names[event]][kwargs.get("fun_name", "")] += 1

    def loaded(event, **kwargs):
        if event == "/jax/compilation_cache/cache_hits":
            events["loaded"][kwargs.get("fun_name", "")] += 1

    jax.monitoring.register_event_duration_secs_listener(timed)
    jax.monitoring.register_event_listener(loaded)
    try:
        yield events
    finally:
        jax.monitoring.unregister_event_duration_listener(timed)
        jax.monitoring.unregister_event_listener(loaded)


@contextlib.contextmanager
def count_compiles():
    """Count the programs compiled inside the block, by XLA or loaded from the persistent
    compilation cache (the tests keep one): `with count_compiles() as n: ...; n[0]` (read
    after the block)."""
    count = [0]
    with program_events() as events:
        yield count
    count[0] = sum(events["compile"].values()) + sum(events["loaded"].values())


def hard_histogram_loop(image, xs, ys, weights, bins):
    """A normalised joint RGB histogram of the pixels nearest (xs, ys) inside the image
    (H, W, 3), a loop over samples: an outside reference for the package's histograms."""
    h, w = image.shape[:2]
    hist = np.zeros((bins, bins, bins))
    for x, y, wt in zip(xs, ys, weights, strict=True):
        if not (0 <= x <= w - 1 and 0 <= y <= h - 1):
            continue
        r, g, b = (int(c) * bins // 256 for c in image[int(np.round(y)), int(np.round(x))])
        hist[r, g, b] += wt
    return hist.ravel() / hist.sum()


def swing_motion(num_frames: int, fps: float = 30.0, seed: int = 0) -> np.ndarray:
    """(T, 3, 3) right-arm motion: elbow and wrist swing mostly in the image plane."""
    rng = np.random.default_rng(seed)
    t = np.arange(num_frames) / fps
    shoulder = np.array([-200.0, 0.0, 1450.0])
    f1, f2 = rng.uniform(0.3, 0.5), rng.uniform(0.4, 0.7)
    a = np.deg2rad(-55 + 35 * np.sin(2 * np.pi * f1 * t))
    elbow = shoulder + 290 * np.stack([np.sin(a), 0.1 * np.sin(a), -np.cos(a)], -1)
    b = a + np.deg2rad(70 + 45 * np.sin(2 * np.pi * f2 * t + 0.5))
    wrist = elbow + 250 * np.stack([np.sin(b), 0.1 * np.cos(b), -np.cos(b)], -1)
    wrist = elbow + 250 * (wrist - elbow) / np.linalg.norm(wrist - elbow, axis=-1, keepdims=True)
    elbow_dir = (elbow - shoulder) / np.linalg.norm(elbow - shoulder, axis=-1, keepdims=True)
    elbow = shoulder + 290 * elbow_dir
    return np.stack([np.broadcast_to(shoulder, elbow.shape), elbow, wrist], 1)


def scale_camera(cam: Camera, scale: float) -> Camera:
    """`cam` with its image `scale` times the size (the same field of view and distortion)."""
    K = np.diag([scale, scale, 1.0]) @ np.asarray(cam.K, float)
    w, h = cam.size
    return cam._replace(K=K, width=round(w * scale), height=round(h * scale))


def scaled_camera(scale: float = 0.5) -> Camera:
    """The SPEC camera at `scale` times its 640 x 480 resolution."""
    return scale_camera(camera_from_dict(SPEC_CAMERA), scale)


def rendered_sequence(num_frames: int = 48, seed: int = 0, fps: float = 30.0, scale: float = 0.5):
    """(frames (T, H, W, 3), camera, truth (T, 3, 3)) rendered by the package's renderer."""
    from hjm_jax.scenes.render import Look, complete_body, procedural_background, render_view

    rng = np.random.default_rng(seed)
    truth = swing_motion(num_frames, fps=fps, seed=seed)
    cam = scaled_camera(scale)
    body = complete_body(
        {"right_shoulder": truth[:, 0], "right_elbow": truth[:, 1], "right_wrist": truth[:, 2]}
    )
    w, h = cam.size
    frames = render_view(
        cam, body, background=procedural_background(h, w, rng), look=Look.random(rng), rng=rng
    )
    return frames, cam, truth


def rendered_views(num_frames: int, seed: int, views: int, hide=(), scale: float = 1.0):
    """(frames per view, cameras, truth) of the swing motion seen by `views` cameras placed
    around it (640 x 480 times `scale`, skew and distortion); in frames `hide` a grey board
    covers the arm."""
    from hjm_jax.scenes.render import Look, complete_body, procedural_background, render_view
    from hjm_jax.scenes.synth import place_cameras

    rng = np.random.default_rng(seed)
    truth = swing_motion(num_frames, seed=seed)
    body = complete_body(
        {"right_shoulder": truth[:, 0], "right_elbow": truth[:, 1], "right_wrist": truth[:, 2]}
    )
    cams = place_cameras(np.concatenate(list(body.values())), views, rng)
    if scale != 1.0:
        cams = [scale_camera(cam, scale) for cam in cams]
    look = Look.random(rng)
    videos = []
    for cam in cams:
        w, h = cam.size
        frames = render_view(
            cam, body, background=procedural_background(h, w, rng), look=look, rng=rng
        )
        videos.append(cover_arm(frames, cam, truth, hide))
    return videos, cams, truth


def both_arms_motion(num_frames: int, fps: float = 30.0, seed: int = 0) -> np.ndarray:
    """(T, 6, 3) both arms: the right arm's swing (`swing_motion` of `seed`) and the left
    arm's, another swing (of `seed + 1`) mirrored across the body's midline (x = -20 mm, as
    the renderer places the body around a right shoulder at x = -200)."""
    right = swing_motion(num_frames, fps, seed)
    left = swing_motion(num_frames, fps, seed + 1) * np.array([-1.0, 1.0, 1.0])
    left[..., 0] -= 40.0
    return np.concatenate([right, left], 1)


def rendered_both_arms(num_frames: int = 40, seed: int = 0, scale: float = 0.5):
    """(frames (T, H, W, 3), camera, truth (T, 6, 3)) of both arms swinging, seen from the
    front by the SPEC camera at `scale`, rendered by the package's renderer."""
    from hjm_jax.joints import joint_names
    from hjm_jax.scenes.render import Look, complete_body, procedural_background, render_view

    rng = np.random.default_rng(seed)
    truth = both_arms_motion(num_frames, seed=seed)
    cam = scaled_camera(scale)
    body = complete_body({n: truth[:, j] for j, n in enumerate(joint_names("both"))})
    w, h = cam.size
    frames = render_view(
        cam, body, background=procedural_background(h, w, rng), look=Look.random(rng), rng=rng
    )
    return frames, cam, truth


def cover_arm(frames: np.ndarray, cam: Camera, truth: np.ndarray, hide) -> np.ndarray:
    """`frames` with a grey board over the whole arm (and 25 px around) in frames `hide`."""
    from hjm_jax.data.calibration import project_points

    frames = frames.copy()
    for t in hide:
        px, _ = project_points(cam, truth[t])
        lo = np.floor(px.min(0) - 25).astype(int).clip(0)
        hi = np.ceil(px.max(0) + 25).astype(int)
        frames[t, lo[1] : hi[1], lo[0] : hi[0]] = (128, 128, 128)
    return frames


_IN_CREATE, _IN_MOVED_TO = 0x100, 0x80


def wait_for_file(path: Path, proc, timeout: float = 300.0) -> None:
    """Block until `path` appears in its (existing) folder, woken by the kernel's inotify
    event for the folder (a file created or renamed into it), not by polling; fails if
    `proc` (a `subprocess.Popen`) ends first or `timeout` seconds pass."""
    libc = ctypes.CDLL(None, use_errno=True)
    fd = libc.inotify_init1(os.O_NONBLOCK | os.O_CLOEXEC)
    assert fd >= 0, os.strerror(ctypes.get_errno())
    try:
        watch = libc.inotify_add_watch(fd, bytes(path.parent), _IN_CREATE | _IN_MOVED_TO)
        assert watch >= 0, os.strerror(ctypes.get_errno())
        deadline = time.monotonic() + timeout
        while not path.exists():
            left = deadline - time.monotonic()
            assert left > 0, f"{path.name} not written in {timeout:.0f} s"
            assert proc.poll() is None, f"the process ended ({proc.returncode}) first"
            # woken by the event; at least once a second to see whether the process lives
            if select.select([fd], [], [], min(left, 1.0))[0]:
                os.read(fd, 1 << 16)
    finally:
        os.close(fd)


def flexion_past_range(pose: np.ndarray, max_flexion: float) -> float:
    """The flexion prior in NumPy: radians by which the elbow's angle between the upper arm
    and the forearm of `pose` (3, 3) exceeds `max_flexion` degrees (0 within it)."""
    u, f = pose[1] - pose[0], pose[2] - pose[1]
    cos = u @ f / np.linalg.norm(u) / np.linalg.norm(f)
    angle = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    return float(np.radians(max(angle - max_flexion, 0.0)))


def turning_body(num_frames: int = 48, seed: int = 0, fps: float = 30.0):
    """Both arms swinging (`both_arms_motion`) on a body that turns about its upright axis
    (up to 25 degrees each way) and steps sideways (200 mm over the clip): {point: (T, 3)}
    of the whole body, rigidly moved about the pelvis of frame 0."""
    from hjm_jax.joints import joint_names
    from hjm_jax.scenes.render import complete_body

    rng = np.random.default_rng(seed)
    arms = both_arms_motion(num_frames, fps, seed)
    body = complete_body({n: arms[:, j] for j, n in enumerate(joint_names("both"))})
    pivot = body["pelvis"][0].copy()
    t = np.arange(num_frames) / fps
    angle = np.deg2rad(25.0) * np.sin(2 * np.pi * rng.uniform(0.3, 0.5) * t + rng.uniform(0, 1))
    angle -= angle[0]
    shift = np.stack([200.0 * t / t[-1], np.zeros_like(t), np.zeros_like(t)], 1)
    c, s = np.cos(angle), np.sin(angle)
    rot = np.zeros((num_frames, 3, 3))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -s, s, c, 1.0
    return {k: np.einsum("tij,tj->ti", rot, v - pivot) + pivot + shift for k, v in body.items()}


def rendered_turning_body(num_frames: int = 48, seed: int = 0, scale: float = 0.5):
    """(frames, camera, body) of `turning_body` seen from the front by the SPEC camera at
    `scale`, rendered by the package's renderer."""
    from hjm_jax.scenes.render import Look, procedural_background, render_view

    rng = np.random.default_rng(seed)
    body = turning_body(num_frames, seed)
    cam = scaled_camera(scale)
    w, h = cam.size
    frames = render_view(
        cam, body, background=procedural_background(h, w, rng), look=Look.random(rng), rng=rng
    )
    return frames, cam, body
