"""Arm motions: SPEC's motion files, and a built-in library generated procedurally.

A motion is `{point name: (T, 3) array}` in world mm, +z up, at a frame rate. Built-in
motions drive the arm by joint angles (upper-arm direction, elbow flexion, forearm twist) so
bone lengths are exact and the elbow stays within the human range (0 to 150 degrees of
flexion). Key poses are joined by minimum-jerk segments, as human reaching is. Every
built-in is seedable; the person faces -y unless walking.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from hjm_jax.data.files import AXES, atomic_output
from hjm_jax.errors import InputError
from hjm_jax.joints import joint_names
from hjm_jax.scenes.render import BODY_POINTS

MAX_FLEXION = np.deg2rad(150.0)
UP = np.array([0.0, 0.0, 1.0])


def min_jerk(s: np.ndarray) -> np.ndarray:
    """The minimum-jerk profile 10 s^3 - 15 s^4 + 6 s^5 on s in [0, 1]."""
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s * s)


def keyframes(times: np.ndarray, keys: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Minimum-jerk interpolation of key values (K, D) at key times (K,), sampled at t."""
    idx = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
    t0, t1 = times[idx], times[idx + 1]
    s = min_jerk((t - t0) / np.maximum(t1 - t0, 1e-9))[:, None]
    return keys[idx] * (1 - s) + keys[idx + 1] * s


class Body:
    """The person's frame: facing direction (horizontal unit) and the right shoulder (T, 3)."""

    def __init__(self, shoulder: np.ndarray, facing: np.ndarray):
        self.shoulder = shoulder
        self.facing = facing / np.linalg.norm(facing, axis=-1, keepdims=True)
        self.right = np.cross(self.facing, UP)  # the person's right side

    def direction(self, elevation, azimuth):
        """Unit vectors from angles in the body frame: elevation 0 hangs down, pi/2 is
        horizontal; azimuth 0 points to the person's right side, pi/2 forward."""
        horiz = np.cos(azimuth)[:, None] * self.right + np.sin(azimuth)[:, None] * self.facing
        return -np.cos(elevation)[:, None] * UP + np.sin(elevation)[:, None] * horiz


def transported_normals(upper: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Unit normals (T, 3) of the upper-arm directions, carried along by parallel transport
    from `start`: continuous wherever the arm goes (a fixed reference axis would flip)."""
    out = np.empty_like(upper)
    n = start
    for t, u in enumerate(upper):
        n = n - (n @ u) * u
        norm = np.linalg.norm(n)
        n = n / norm if norm > 1e-9 else np.cross(u, [1.0, 0.0, 0.0])
        out[t] = n
    return out


def arm_from_angles(body: Body, bones, elevation, azimuth, flexion, twist):
    """Elbow and wrist (T, 3) from joint angles. At the first frame twist 0 bends the forearm
    towards the body's up (or forward, for an arm held up); the bend plane then follows the
    upper arm continuously."""
    upper = body.direction(elevation, azimuth)
    ref = body.facing[0] if abs(upper[0] @ UP) > 0.9 else UP
    p1 = transported_normals(upper, ref)
    p2 = np.cross(upper, p1)
    flexion = np.clip(flexion, 0.0, MAX_FLEXION)
    bend = np.cos(twist)[:, None] * p1 + np.sin(twist)[:, None] * p2
    fore = np.cos(flexion)[:, None] * upper + np.sin(flexion)[:, None] * bend
    elbow = body.shoulder + bones[0] * upper
    wrist = elbow + bones[1] * fore
    return elbow, wrist


def _body_points(body: Body, elbow, wrist, rng, swing=None) -> dict[str, np.ndarray]:
    """All rendered points around the right arm: torso, head, hips, a relaxed left arm."""
    s, r, f = body.shoulder, body.right, body.facing
    neck = s - 180.0 * r + 40.0 * UP
    pelvis = neck - 560.0 * UP
    left_shoulder = s - 360.0 * r
    # The left arm hangs, swinging in the walking plane by `swing` (radians) when given.
    pitch = np.zeros(len(s)) if swing is None else swing
    hang = -np.cos(pitch)[:, None] * UP + np.sin(pitch)[:, None] * f
    left_elbow = left_shoulder + 285.0 * hang - 30.0 * r
    fore = -np.cos(1.3 * pitch + 0.3)[:, None] * UP + np.sin(1.3 * pitch + 0.3)[:, None] * f
    left_wrist = left_elbow + 250.0 * fore
    return {
        "right_shoulder": s,
        "right_elbow": elbow,
        "right_wrist": wrist,
        "neck": neck,
        "head": neck + 230.0 * UP + 20.0 * f,
        "pelvis": pelvis,
        "left_shoulder": left_shoulder,
        "left_elbow": left_elbow,
        "left_wrist": left_wrist,
        "right_hip": pelvis + 110.0 * r,
        "left_hip": pelvis - 110.0 * r,
    }


def _standing(num: int, rng) -> Body:
    sway = 8.0 * np.sin(2 * np.pi * 0.2 * np.arange(num) / 60.0 + rng.uniform(0, 6))
    shoulder = np.array([-200.0, 0.0, 1450.0]) + np.stack([sway, 0 * sway, 0 * sway], -1)
    return Body(shoulder, np.broadcast_to([0.0, -1.0, 0.0], (num, 3)).copy())


def _bones(rng) -> np.ndarray:
    return np.array([rng.uniform(270, 310), rng.uniform(235, 265)])


def _keyed(num, fps, rng, ranges, hold, move):
    """Random key poses in `ranges` [(lo, hi)] per angle, each reached in `move` s then held."""
    times, keys, t = [0.0], [], 0.0
    lo, hi = np.array(ranges).T
    keys.append(lo + (hi - lo) * rng.uniform(0.3, 0.7, lo.shape))
    while t < num / fps + 1.0:
        t += rng.uniform(*move)
        times.append(t)
        keys.append(lo + (hi - lo) * rng.uniform(0, 1, lo.shape))
        t += rng.uniform(*hold)
        times.append(t)
        keys.append(keys[-1])
    return keyframes(np.array(times), np.array(keys), np.arange(num) / fps)


def gesture(num: int, fps: float, rng) -> dict[str, np.ndarray]:
    """Slow conversational gestures: the forearm drifts between relaxed key poses."""
    ang = _keyed(
        num, fps, rng, [(0.2, 0.9), (0.8, 1.9), (0.6, 1.8), (-0.6, 0.6)], (0.1, 0.5), (0.9, 1.6)
    )
    body = _standing(num, rng)
    elbow, wrist = arm_from_angles(body, _bones(rng), *ang.T)
    return _body_points(body, elbow, wrist, rng)


def reach(num: int, fps: float, rng) -> dict[str, np.ndarray]:
    """Reaches to random targets in front and to the side, minimum-jerk, with short holds."""
    ang = _keyed(
        num, fps, rng, [(0.4, 1.6), (0.3, 1.5), (0.1, 1.9), (-0.8, 0.4)], (0.2, 0.6), (0.5, 0.9)
    )
    body = _standing(num, rng)
    elbow, wrist = arm_from_angles(body, _bones(rng), *ang.T)
    return _body_points(body, elbow, wrist, rng)


def wave(num: int, fps: float, rng) -> dict[str, np.ndarray]:
    """Waving: the upper arm raised to the side, the forearm swinging in the frontal plane."""
    t = np.arange(num) / fps
    freq = rng.uniform(1.0, 1.6)
    ramp = min_jerk(t / 0.8)
    elevation = ramp * rng.uniform(1.2, 1.5)
    azimuth = np.full(num, rng.uniform(0.0, 0.4))
    flexion = ramp * (1.0 + 0.4 * np.sin(2 * np.pi * freq * t))
    twist = np.full(num, rng.uniform(-0.3, 0.3))
    body = _standing(num, rng)
    elbow, wrist = arm_from_angles(body, _bones(rng), elevation, azimuth, flexion, twist)
    return _body_points(body, elbow, wrist, rng)


def _cycles(num, fps, rng, period, phases):
    """Angles of a repeated action: `phases` = [(duration s, key angles)], looping."""
    times, keys, t = [0.0], [phases[-1][1]], 0.0
    while t < num / fps + period:
        for duration, key in phases:
            t += duration * rng.uniform(0.9, 1.1)
            times.append(t)
            keys.append(np.asarray(key) + rng.normal(0, 0.05, len(key)))
        t += rng.uniform(0.2, 0.6)
        times.append(t)
        keys.append(keys[-1])
    return keyframes(np.array(times), np.array(keys), np.arange(num) / fps)


def throw(num: int, fps: float, rng) -> dict[str, np.ndarray]:
    """Overarm throws: wind-up behind the head, a fast release (wrist ~3 m/s), recovery."""
    phases = [
        (0.7, (2.0, -0.3, 1.5, 0.2)),  # wind-up: arm up and back, elbow flexed
        (0.45, (1.5, 1.2, 0.3, 0.0)),  # release forward
        (0.35, (1.0, 1.4, 0.4, 0.0)),  # follow-through
        (0.7, (0.3, 0.9, 0.5, 0.0)),  # back to rest
    ]
    ang = _cycles(num, fps, rng, 2.0, phases)
    body = _standing(num, rng)
    elbow, wrist = arm_from_angles(body, _bones(rng), *ang.T)
    return _body_points(body, elbow, wrist, rng)


def box(num: int, fps: float, rng) -> dict[str, np.ndarray]:
    """Boxing jabs: from the guard, the fist shoots forward (towards the camera) and back."""
    return _jabs(num, fps, rng, out=0.24, back=0.3, hold=0.35, period=0.8)


def jab(num: int, fps: float, rng) -> dict[str, np.ndarray]:
    """Fast jabs, as captured boxing moves: the fist shoots out in about a tenth of a second
    (the wrist 100-150 mm between frames at 60 Hz at its fastest) and snaps back."""
    return _jabs(num, fps, rng, out=0.09, back=0.14, hold=0.3, period=0.6)


def _jabs(num, fps, rng, *, out, back, hold, period) -> dict[str, np.ndarray]:
    """Jabs from the guard: out in `out` s, back in `back`, the guard held `hold`."""
    guard = (0.7, 1.4, 2.2, 0.1)
    phases = [(out, (1.45, 1.45, 0.15, 0.0)), (back, guard), (hold, guard)]
    ang = _cycles(num, fps, rng, period, phases)
    body = _standing(num, rng)
    elbow, wrist = arm_from_angles(body, _bones(rng), *ang.T)
    return _body_points(body, elbow, wrist, rng)


def walk(num: int, fps: float, rng) -> dict[str, np.ndarray]:
    """Walking across the view (1.2 to 1.6 m travelled): the shoulder moves, bobs and sways,
    the arm swings forward and back."""
    return _walk(num, fps, rng, np.array([1.0, 0.0, 0.0]))


def approach(num: int, fps: float, rng) -> dict[str, np.ndarray]:
    """Walking towards the camera (1.2 to 1.6 m travelled along the view): the subject grows
    in the image as the shoulder comes nearer, the arm swings."""
    return _walk(num, fps, rng, np.array([0.0, -1.0, 0.0]))


def _walk(num: int, fps: float, rng, heading: np.ndarray) -> dict[str, np.ndarray]:
    """Walking along `heading` (horizontal unit vector), centred on the standing shoulder."""
    t = np.arange(num) / fps
    distance = rng.uniform(1200.0, 1600.0)
    progress = distance * (t / max(t[-1], 1e-6))
    step = rng.uniform(0.85, 1.05)  # arm-swing cycles per second
    start = np.array([-200.0, 0.0, 1450.0]) - heading * distance / 2
    side = np.cross(UP, heading)
    shoulder = (
        start
        + progress[:, None] * heading
        + (10.0 * np.sin(2 * np.pi * step * t))[:, None] * side
        + (15.0 * np.sin(4 * np.pi * step * t))[:, None] * UP
    )
    body = Body(shoulder, np.broadcast_to(heading, (num, 3)).copy())
    swing = np.sin(2 * np.pi * step * t)
    # The swing is a signed pitch in the walking plane, turned into the body-frame angles.
    forward = 0.4 * swing
    upper_dir = -np.cos(forward)[:, None] * UP + np.sin(forward)[:, None] * body.facing
    upper_dir = upper_dir + 0.08 * body.right  # arms hang slightly out
    elevation = np.arccos(np.clip(-(upper_dir @ UP) / np.linalg.norm(upper_dir, axis=-1), -1, 1))
    horiz = upper_dir - (upper_dir @ UP)[:, None] * UP
    azimuth = np.arctan2(np.sum(horiz * body.facing, -1), np.sum(horiz * body.right, -1))
    flexion = 0.35 + 0.25 * (1 + np.sin(2 * np.pi * step * t + 0.6))
    elbow, wrist = arm_from_angles(body, _bones(rng), elevation, azimuth, flexion, np.zeros(num))
    return _body_points(body, elbow, wrist, rng, swing=-0.4 * swing)


BUILT_IN: dict[str, tuple[Callable, str]] = {
    "gesture": (gesture, "slow conversational gestures"),
    "reach": (reach, "minimum-jerk reaches to random targets"),
    "wave": (wave, "waving with the forearm in the frontal plane"),
    "throw": (throw, "overarm throws, wrist up to ~3 m/s"),
    "box": (box, "boxing jabs towards the camera"),
    "walk": (walk, "walking across the view, the shoulder travels over a metre"),
    "approach": (approach, "walking towards the camera, over a metre"),
    "jab": (jab, "fast boxing jabs towards the camera, wrist up to ~9 m/s"),
}


def built_in(
    name: str, num_frames: int = 300, fps: float = 60.0, seed: int = 0
) -> dict[str, np.ndarray]:
    """A built-in motion as {point: (T, 3)} (see `BUILT_IN`)."""
    if name not in BUILT_IN:
        raise InputError(f"{name}: not a built-in motion (try: {', '.join(BUILT_IN)})")
    rng = np.random.default_rng(seed)
    return BUILT_IN[name][0](int(num_frames), float(fps), rng)


def point_names(arm: str = "right") -> tuple[str, ...]:
    """Column groups a motion file may hold: the arm's three joints, then body points."""
    arm_joints = joint_names(arm)
    other = [p for p in BODY_POINTS if p not in arm_joints]
    if arm == "left":
        other = [
            p
            for p in other + ["right_shoulder", "right_elbow", "right_wrist"]
            if p not in arm_joints
        ]
    return (*arm_joints, *other)


def write_motion(path: str | os.PathLike, points: dict[str, np.ndarray]) -> None:
    """Write a motion file (the track CSV's layout plus any body points), atomically."""
    names = [n for n in point_names("right") if n in points] + [
        n for n in points if n not in point_names("right")
    ]
    num = next(iter(points.values())).shape[0]
    with atomic_output(path) as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["frame"] + [f"{n}_{a}" for n in names for a in AXES])
        for t in range(num):
            w.writerow([t] + [f"{v:.4f}" for n in names for v in points[n][t]])


def read_motion(path: str | os.PathLike, arm: str = "right") -> dict[str, np.ndarray]:
    """Read a motion file: the arm's joints are required, known body points optional."""
    path = Path(path)
    if not path.is_file():
        raise InputError(
            f"{path}: file not found (and not a built-in motion: {', '.join(BUILT_IN)})"
        )
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read ({e.__class__.__name__})") from None
    if len(rows) < 2:
        raise InputError(f"{path}: no frames")
    header = [h.strip() for h in rows[0]]
    known = point_names(arm)
    out = {}
    try:
        data = np.array([[float(v) for v in r] for r in rows[1:] if r], np.float64)
    except ValueError:
        raise InputError(f"{path}: a value is not a number") from None
    if data.ndim != 2 or data.shape[1] != len(header):
        raise InputError(f"{path}: rows do not all have {len(header)} fields")
    if not np.all(np.isfinite(data)):
        raise InputError(f"{path}: holds a non-finite value")
    for name in known:
        cols = [f"{name}_{a}" for a in AXES]
        if all(c in header for c in cols):
            out[name] = data[:, [header.index(c) for c in cols]]
        elif name in joint_names(arm):
            raise InputError(f"{path}: header lacks {cols[0]!r}")
    return out
