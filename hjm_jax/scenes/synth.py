"""`hjm synth`: a motion rendered into a SPEC sequence folder with exact ground truth.

Cameras are placed around the subject (view 0 in front, the others at growing angles to
either side), each aimed at the motion's centre with a focal length that keeps the whole
motion in view, a small skew and mild lens distortion, as real calibrations have.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from hjm_jax.data.calibration import Camera, camera_from_dict, project_points
from hjm_jax.data.files import check_output_folder, umask_mode, write_joint_csv
from hjm_jax.data.keypoints import write_keypoints_csv, write_openpose_folder
from hjm_jax.data.opencv import cv2
from hjm_jax.errors import InputError
from hjm_jax.joints import joint_names, other_arm, sides, torso_names
from hjm_jax.scenes import detector
from hjm_jax.scenes.render import (
    Look,
    Occluder,
    complete_body,
    procedural_background,
    render_view,
)

WIDTH, HEIGHT = 640, 480


def look_at(centre_of_camera: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World -> camera rotation (OpenCV axes: x right, y down, z forward), +z world up."""
    z = target - centre_of_camera
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def place_cameras(
    points: np.ndarray,
    views: int,
    rng: np.random.Generator,
    distance: tuple[float, float] | None = None,
) -> list[Camera]:
    """`views` cameras around points (N, 3) of the whole motion.

    Without `distance`, each camera is 3.2-4 m away with a focal length that makes the motion
    fill the frame (a large subject, all of it in view). With `distance` (lo, hi) mm, each is
    that far from the motion's centre with an ordinary lens (focal length 600-900 px at
    640x480, a 40-56 degree field of view): a small subject, as in real recordings, which
    may leave the image.
    """
    centre = 0.5 * (points.min(0) + points.max(0))
    cams = []
    for v in range(views):
        side = (-1) ** v * ((v + 1) // 2)  # 0, -1, +1, -2, +2, ...
        azimuth = np.deg2rad(50.0 * side + rng.uniform(-8, 8))
        far = rng.uniform(3200.0, 4000.0) if distance is None else rng.uniform(*distance)
        height = centre[2] + rng.uniform(-150.0, 250.0)
        position = centre + far * np.array([np.sin(azimuth), -np.cos(azimuth), 0.0])
        position[2] = height
        R = look_at(position, centre)
        t = -R @ position
        x_cam = points @ R.T + t
        ratio = x_cam[:, :2] / x_cam[:, 2:3]
        if distance is None:
            f = min(
                0.42 * WIDTH / np.abs(ratio[:, 0]).max(), 0.42 * HEIGHT / np.abs(ratio[:, 1]).max()
            )
            f = float(np.clip(f, 350.0, 2500.0))
        else:
            f = rng.uniform(600.0, 900.0) * WIDTH / 640.0
        K = [
            [f, rng.uniform(-1.0, 1.0), WIDTH / 2 + rng.uniform(-8, 8)],
            [0.0, f * rng.uniform(0.99, 1.01), HEIGHT / 2 + rng.uniform(-8, 8)],
            [0.0, 0.0, 1.0],
        ]
        dist = [
            rng.uniform(-0.15, 0.05),
            rng.uniform(-0.05, 0.05),
            rng.normal(0, 5e-4),
            rng.normal(0, 5e-4),
            0.0,
        ]
        cams.append(
            camera_from_dict(
                {
                    "width": WIDTH,
                    "height": HEIGHT,
                    "K": K,
                    "dist": dist,
                    "R": R.tolist(),
                    "t": t.tolist(),
                }
            )
        )
    return cams


PHOTOS = Path(__file__).parent / "photos"


def photo_names() -> list[str]:
    """The built-in photographs (see photos/README.md for their sources)."""
    return sorted(p.stem for p in PHOTOS.glob("*.jpg"))


def load_background(path: str | os.PathLike) -> np.ndarray:
    """A photograph as RGB uint8 (validated): a file, or `photo:NAME` for a built-in one."""
    text = str(path)
    if text.startswith("photo:"):
        name = text[len("photo:") :]
        if name not in photo_names():
            have = ", ".join(photo_names())
            raise InputError(f"--background {text}: no built-in photo {name!r} (have: {have})")
        path = PHOTOS / f"{name}.jpg"
    path = Path(path)
    if not path.is_file():
        raise InputError(f"--background {path}: file not found")
    img = cv2.imdecode(np.fromfile(str(path), np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"--background {path}: cannot read image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _view_background(photo: np.ndarray | str | None, rng: np.random.Generator) -> np.ndarray:
    """A view's background: procedural (None), a crop of a photograph, or of a random
    built-in one ("photo": each view its own)."""
    if photo is None:
        return procedural_background(HEIGHT, WIDTH, rng)
    if isinstance(photo, str):
        names = photo_names()
        photo = load_background(f"photo:{names[rng.integers(len(names))]}")
    h, w = photo.shape[:2]
    ch, cw = int(h * rng.uniform(0.75, 1.0)), int(w * rng.uniform(0.75, 1.0))
    y, x = rng.integers(0, h - ch + 1), rng.integers(0, w - cw + 1)
    return np.ascontiguousarray(photo[y : y + ch, x : x + cw])


def place_occluders(
    points: np.ndarray, camera: Camera, count: int, rng: np.random.Generator
) -> tuple[Occluder, ...]:
    """`count` occluders between the first camera and the subject: upright poles and
    horizontal bars (a chair back, a table edge) that hide part of the arm's range of motion
    in that view (others see them elsewhere)."""
    lo, hi = points.min(0), points.max(0)
    centre = 0.5 * (lo + hi)
    eye = -np.asarray(camera.R).T @ np.asarray(camera.t)
    out = []
    for _ in range(count):
        at = centre + rng.uniform(0.25, 0.55) * (eye - centre)
        across = np.asarray(camera.R)[0]
        at = at + rng.uniform(-0.5, 0.5) * (hi[0] - lo[0] + 400.0) * across
        colour = rng.uniform(30, 220, 3)
        if rng.random() < 0.5:  # a pole from the floor
            top = at.copy()
            top[2] = rng.uniform(lo[2] + 200.0, hi[2] + 300.0)
            a, b = np.array([at[0], at[1], 0.0]), top
            radius = rng.uniform(25.0, 60.0)
        else:  # a bar across
            at[2] = rng.uniform(lo[2], hi[2])
            half = rng.uniform(250.0, 600.0) * across
            a, b, radius = at - half, at + half, rng.uniform(20.0, 45.0)
        out.append(Occluder(a, b, float(radius), colour))
    return tuple(out)


KEYPOINT_FORMATS = ("csv", "openpose")


def write_keypoints(
    folder: Path,
    camera: Camera,
    body: dict[str, np.ndarray],
    arm: str,
    layout: str,
    rng: np.random.Generator,
    model: detector.DetectorModel | None = None,
) -> None:
    """Simulated detections (`scenes.detector`) of both arms in one view, written as
    `keypoints.csv` ("csv": the subject alone) or `keypoints/` ("openpose": everyone)."""
    if layout not in KEYPOINT_FORMATS:
        raise InputError(f"--keypoints: must be one of {', '.join(KEYPOINT_FORMATS)}")
    arms = [np.stack([body[n] for n in joint_names(a)], 1) for a in (arm, other_arm(arm))]
    uv, visible = project_points(camera, np.stack(arms, 1))  # (T, 2, 3, 2)
    uv = np.where(visible[..., None], uv, -1e4)  # behind the camera: outside, missed
    people, subject = detector.simulate(uv, camera.size, rng, model)
    if layout == "csv":
        own = np.stack([p[s] for p, s in zip(people, subject, strict=True)])
        write_keypoints_csv(folder / "keypoints.csv", own, arm)
    else:
        write_openpose_folder(folder / "keypoints", people, arm)


def write_video(path: Path, frames: np.ndarray, fps: float) -> None:
    h, w = frames.shape[1:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    if not writer.isOpened():
        raise InputError(f"{path}: cannot write an mp4v video")
    try:
        for f in frames:
            writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()


def prepare_output_folder(out: Path, flag: str = "--out") -> None:
    """Refuse to replace a folder that is not ours to replace."""
    check_output_folder(out, flag)
    if out.is_dir() and any(out.iterdir()) and not (out / "init.json").is_file():
        raise InputError(f"{flag} {out}: exists, is not empty and is not a sequence folder")


def replace_folder(tmp: Path, out: Path) -> None:
    """Move the finished folder `tmp` to `out`, replacing an earlier sequence there."""
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old.", dir=out.parent))
        os.replace(out, old / out.name)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)


def synthesise(
    points: dict[str, np.ndarray],
    out: str | os.PathLike,
    *,
    views: int = 1,
    seed: int = 0,
    fps: float = 60.0,
    background: np.ndarray | str | None = None,
    arm: str = "right",
    noise: float = 2.5,
    drift: float = 0.04,
    blur: bool = False,
    distance: tuple[float, float] | None = None,
    clothing: str = "striped",
    occluders: int = 0,
    keypoints: str | None = None,
    detector_model: detector.DetectorModel | None = None,
) -> Path:
    """Render `points` ({name: (T, 3)} world mm, +z up) into the sequence folder `out`.

    `background`: None (procedural), a photograph (RGB array), or "photo" (a random built-in
    photograph per view). `distance`, `clothing` and `occluders` render the conditions of
    real recordings: a small subject 3-5 m away, plain clothing, things in front of the arm
    (see `place_cameras`, `Look.random`, `place_occluders`). `keypoints` ("csv" or
    "openpose") writes detector-like keypoints beside each view (`scenes.detector`; csv:
    `keypoints.csv` with both arms, openpose: `keypoints/` of BODY_25 JSON, with the
    second person the detector sometimes sees).
    """
    out = Path(out)
    prepare_output_folder(out)
    rng = np.random.default_rng(seed)
    first = sides(arm)[0]  # "both": the right arm's, the left's as given or placed beside it
    body = complete_body(points, first)
    truth = np.stack([body[n] for n in joint_names(arm)], 1)
    everything = np.concatenate([v for v in body.values()], 0)
    cameras = place_cameras(everything, views, rng, distance)
    look = Look.random(rng, clothing)
    things = place_occluders(everything, cameras[0], occluders, rng)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    os.chmod(tmp, umask_mode(directory=True))
    try:
        dirs = [tmp] if views == 1 else [tmp / f"cam{v}" for v in range(views)]
        for d, cam in zip(dirs, cameras, strict=True):
            d.mkdir(exist_ok=True)
            frames = render_view(
                cam,
                body,
                background=_view_background(background, rng),
                look=look,
                rng=rng,
                noise=noise,
                drift=drift,
                blur=blur,
                occluders=things,
            )
            write_video(d / "video.mp4", frames, fps)
            (d / "camera.json").write_text(json.dumps(cam.to_dict(), indent=1) + "\n")
            if keypoints is not None:
                write_keypoints(d, cam, body, first, keypoints, rng, detector_model)
        init = {n: truth[0, j].tolist() for j, n in enumerate(joint_names(arm))}
        # The torso's points at frame 0 beside the arm (a tracked torso hangs the arm on them).
        for name in torso_names(first)[1:]:
            init.setdefault(name, body[name][0].tolist())
        (tmp / "init.json").write_text(json.dumps(init, indent=1) + "\n")
        write_joint_csv(tmp / "truth.csv", truth, arm)
        replace_folder(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
