"""`hjm init`: the pose at frame 0 (init.json) from the joints' pixel positions, clicked or
read off the keypoints of frame 0 (`--from-keypoints`).

A joint clicked in two or more views is triangulated. A joint clicked in one view lies on
that view's ray: the shoulder at `--shoulder-distance` from the camera centre, the elbow and
the wrist where the ray meets the bone-length sphere around their parent (two meetings:
`near` or `far` from the camera). NumPy and OpenCV only.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from hjm_jax.data.calibration import Camera
from hjm_jax.data.files import output_file, read_json, write_json
from hjm_jax.data.geometry import ray, ray_sphere, reproject, triangulate
from hjm_jax.errors import InputError
from hjm_jax.joints import joint_names, sides

# Winter's anthropometric ratios (Biomechanics and Motor Control of Human Movement, table
# 4.1): upper arm 0.186 and forearm 0.146 of body height; for a 1700 mm adult.
DEFAULT_HEIGHT = 1700.0
BONE_RATIOS = (0.186, 0.146)


def parse_bones(text: str | None, height: float = DEFAULT_HEIGHT) -> tuple[float, float]:
    """`--bones UPPER,FORE`, or the bones of a body `height` mm tall (Winter's ratios)."""
    if text is None:
        if not 1000.0 <= height <= 2500.0:
            raise InputError(f"--height: must be 1000-2500 mm, got {height:g}")
        return tuple(height * r for r in BONE_RATIOS)
    try:
        bones = tuple(float(v) for v in text.split(","))
    except ValueError:
        bones = ()
    if len(bones) != 2 or not all(50.0 <= b <= 1000.0 for b in bones):
        raise InputError(f"--bones: must be UPPER_MM,FORE_MM, each 50-1000 mm, got {text!r}")
    return bones


def read_clicks(
    path: str, names: list[str], cameras: list[Camera], arm: str, others: tuple[str, ...] = ()
) -> dict:
    """{joint: {view index: (u, v)}} of `arm`'s joints from CLICKS.json, checked against the
    views and images; the joints named in `others` (another arm's) are allowed and left out."""
    data = read_json(path)
    if not isinstance(data, dict) or not data:
        raise InputError(f'{path}: expected an object of views, e.g. {{"cam0": {{...}}}}')
    joints = joint_names(arm)
    clicks: dict[str, dict[int, np.ndarray]] = {j: {} for j in joints}
    for view, points in data.items():
        if view not in names:
            raise InputError(
                f"{path}: no view {view!r} in the sequence (views: {', '.join(names)})"
            )
        if not isinstance(points, dict):
            raise InputError(f"{path}: {view} must map joint names to [u, v]")
        i = names.index(view)
        w, h = cameras[i].size
        for joint, uv in points.items():
            if joint in others:
                continue
            if joint not in joints:
                raise InputError(
                    f"{path}: {view}: unknown joint {joint!r} (want {', '.join(joints)})"
                )
            try:
                uv = np.asarray(uv, np.float64)
            except (TypeError, ValueError):
                uv = np.zeros(0)
            if uv.shape != (2,) or not np.all(np.isfinite(uv)):
                raise InputError(f"{path}: {view}: {joint} must be [u, v] pixels")
            if not (-0.5 <= uv[0] <= w - 0.5 and -0.5 <= uv[1] <= h - 0.5):
                raise InputError(
                    f"{path}: {view}: {joint} at ({uv[0]:g}, {uv[1]:g}) is outside the "
                    f"{w}x{h} image"
                )
            clicks[joint][i] = uv
    for joint in joints:
        if not clicks[joint]:
            raise InputError(f"{path}: {joint} is not given in any view")
    return clicks


def solve_pose(
    clicks: dict,
    cameras: list[Camera],
    names: list[str],
    arm: str,
    bones: tuple[float, float],
    shoulder_distance: float | None,
    branches: tuple[str, str],
    where: str = "--pixels",
    other: dict | None = None,
) -> np.ndarray:
    """(3, 3) pose from the clicks: triangulated where seen twice, else on the ray. A joint
    placed on a ray adds its other meeting with the sphere to `other` (given its parent as
    placed), for inspection."""
    joints = joint_names(arm)
    pose = np.zeros((3, 3))
    for j, joint in enumerate(joints):
        seen = clicks[joint]
        if len(seen) >= 2:
            views = sorted(seen)
            pose[j] = triangulate([cameras[i] for i in views], [seen[i] for i in views])
            continue
        ((i, uv),) = seen.items()
        origin, direction = ray(cameras[i], uv)
        if j == 0:
            if shoulder_distance is None:
                raise InputError(
                    f"--shoulder-distance: {joint} is given in one view only ({names[i]}); "
                    "give its distance from that camera in mm"
                )
            pose[0] = origin + shoulder_distance * direction
            continue
        bone, parent = bones[j - 1], pose[j - 1]
        near, far, gap = ray_sphere(origin, direction, parent, bone)
        if gap > 0:
            raise InputError(
                f"{where}: {names[i]}: the ray through {joint} misses the {bone:.0f} mm sphere "
                f"around {joints[j - 1]} by {gap:.0f} mm (check the clicks, --bones, "
                "--shoulder-distance)"
            )
        s = near if branches[j - 1] == "near" else far
        if s <= 0:
            raise InputError(f"{where}: {names[i]}: {joint} would lie behind the camera")
        pose[j] = origin + s * direction
        if other is not None:
            other[joint] = origin + (far if s == near else near) * direction
    return pose


def reprojection(pose: np.ndarray, clicks: dict, cameras: list[Camera], arm: str) -> list:
    """Mean pixel error per view over the joints clicked in it (None where none is)."""
    joints = joint_names(arm)
    out = []
    for i, cam in enumerate(cameras):
        errs = [
            float(np.linalg.norm(reproject(cam, pose[j]) - clicks[n][i]))
            for j, n in enumerate(joints)
            if i in clicks[n]
        ]
        out.append(float(np.mean(errs)) if errs else None)
    return out


def recording_files(seq: Path) -> list[Path]:
    """The camera files, videos and frames of a sequence folder: what `--out` must not be."""
    from hjm_jax.data.camera_files import GROUP_FILE, VIEW_FILES
    from hjm_jax.data.sequence import VIDEO_NAMES

    names = {*VIEW_FILES, GROUP_FILE, *VIDEO_NAMES}
    return [
        p for p in seq.rglob("*") if p.is_file() and (p.name in names or p.parent.name == "frames")
    ]


# A keypoint this confident or more counts as a click (frame 0) or a triangulation's input.
MIN_CONFIDENCE = 0.3


def keypoint_clicks(keypoints: list, names: list[str], arm: str, t: int = 0) -> dict:
    """{joint: {view index: (u, v)}} of frame t's confident detections of this arm (each
    view's most confident person)."""
    joints = joint_names(arm)
    clicks: dict[str, dict[int, np.ndarray]] = {j: {} for j in joints}
    for i, kp in enumerate(keypoints):
        if kp is None:
            continue
        for j, joint in enumerate(joints):
            u, v, c = kp[t, 0, 0, j]
            if c >= MIN_CONFIDENCE:
                clicks[joint][i] = np.array([u, v], np.float64)
    for joint in joints:
        if not clicks[joint]:
            raise InputError(
                f"--from-keypoints: {joint} is not detected in frame 0 of any view "
                f"({', '.join(names)}); click it instead (--pixels)"
            )
    return clicks


def keypoint_bones(keypoints: list, cameras: list[Camera], most: int = 200):
    """The median upper-arm and forearm lengths (mm) over the frames (at most `most`,
    evenly spaced) where both ends of a bone are detected confidently in two views or more
    and triangulated; None where fewer than 5 frames give a bone."""
    frames = len(next(k for k in keypoints if k is not None))
    lengths: list[list[float]] = [[], []]
    for t in np.unique(np.linspace(0, frames - 1, min(most, frames)).astype(int)):
        seen = {
            j: [
                i
                for i, k in enumerate(keypoints)
                if k is not None and k[t, 0, 0, j, 2] >= MIN_CONFIDENCE
            ]
            for j in range(3)
        }
        points = {
            j: triangulate(
                [cameras[i] for i in v], [keypoints[i][t, 0, 0, j, :2] for i in v], steps=2
            )
            for j, v in seen.items()
            if len(v) >= 2
        }
        for b in (0, 1):
            if b in points and b + 1 in points:
                lengths[b].append(float(np.linalg.norm(points[b + 1] - points[b])))
    if min(len(x) for x in lengths) < 5:
        return None
    return tuple(float(np.median(x)) for x in lengths)


def run(args: Any) -> int:
    from hjm_jax.data.sequence import load_cameras

    if bool(args.pixels) == bool(args.from_keypoints):
        raise InputError(
            "--pixels: give a CLICKS.json of the joints' pixel positions, or --from-keypoints"
        )
    seq = Path(args.seq)
    arms = sides(args.arm)
    views = [load_cameras(seq, side, args.skeleton, keypoints=args.from_keypoints) for side in arms]
    given = [Path(args.pixels)] if args.pixels else []
    inputs = [*given, *recording_files(seq)]
    out = output_file(args.out or str(seq / "init.json"), "--out", inputs)
    if out.exists() and not args.force:
        raise InputError(f"--out {out}: exists; give --force to replace it")
    poses = {}
    for side, (names, cameras, keypoints) in zip(arms, views, strict=True):
        label = f"{side} arm: " if len(arms) > 1 else ""
        pose = _solve_arm(args, side, label, names, cameras, keypoints)
        names_of_arm = joint_names(side)
        poses.update({n: [round(float(v), 3) for v in pose[j]] for j, n in enumerate(names_of_arm)})
    write_json(out, poses)
    print(f"wrote {out}")
    return 0


def _solve_arm(args: Any, arm: str, label: str, names, cameras, keypoints) -> np.ndarray:
    """One arm's pose (3, 3) from its clicks or keypoints, its report printed (each line
    after `label`)."""
    if keypoints is None:
        bones = parse_bones(args.bones, args.height)
        others = tuple(n for n in joint_names(args.arm) if n not in joint_names(arm))
        clicks = read_clicks(args.pixels, names, cameras, arm, others)
    else:
        clicks = keypoint_clicks(keypoints, names, arm)
        measured = None
        if args.bones is None and sum(k is not None for k in keypoints) >= 2:
            measured = keypoint_bones(keypoints, cameras)
        bones = measured or parse_bones(args.bones, args.height)
        if measured:
            print(
                f"{label}bones from the triangulated keypoints: {bones[0]:.0f}, {bones[1]:.0f} mm"
            )
    other: dict = {}
    pose = solve_pose(
        clicks,
        cameras,
        names,
        arm,
        bones,
        args.shoulder_distance,
        (args.elbow, args.wrist),
        other=other,
    )
    if keypoints is not None:
        # Detections are noisier than clicks: the pose keeps the bones' lengths (measured
        # over the whole sequence, or given), each child along its triangulated direction.
        for j in (1, 2):
            d = pose[j] - pose[j - 1]
            pose[j] = pose[j - 1] + bones[j - 1] * d / max(float(np.linalg.norm(d)), 1e-9)
    errors = reprojection(pose, clicks, cameras, arm)
    joints = joint_names(arm)
    for j, n in enumerate(joints):
        how = "triangulated" if len(clicks[n]) >= 2 else f"on the ray of {names[min(clicks[n])]}"
        x, y, z = pose[j]
        print(f"{n:<16} [{x:9.1f}, {y:9.1f}, {z:9.1f}] mm  ({how})")
    for n, p in other.items():
        branch = {"near": "far", "far": "near"}[args.elbow if n == joints[1] else args.wrist]
        print(f"  (--{n.split('_')[-1]} {branch}: [{p[0]:9.1f}, {p[1]:9.1f}, {p[2]:9.1f}] mm)")
    lengths = [np.linalg.norm(pose[1] - pose[0]), np.linalg.norm(pose[2] - pose[1])]
    print(f"{label}upper arm {lengths[0]:.0f} mm, forearm {lengths[1]:.0f} mm")
    for name, e in zip(names, errors, strict=True):
        if e is not None:
            print(f"{label}{name}: reprojection error {e:.2f} px")
    return pose
