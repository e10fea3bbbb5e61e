"""A sequence: views (frames read lazily), their cameras, the initial pose and optional truth.

Frames come from a video, a folder of images or an in-memory array; all are served to the
tracker in fixed-size chunks, so memory does not grow with the video's length.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from hjm_jax.data.calibration import Camera, as_camera, project_points
from hjm_jax.data.camera_files import sequence_cameras
from hjm_jax.data.files import (
    natural_key,
    pose_from_init,
    read_joint_csv,
    read_json,
    torso_from_init,
)
from hjm_jax.data.keypoints import MAX_PEOPLE, from_array, view_keypoints
from hjm_jax.data.opencv import cv2
from hjm_jax.data.swaps import untangle_in_time
from hjm_jax.errors import InputError
from hjm_jax.joints import ARMS, joint_names, sides

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm"}
VIDEO_NAMES = ("video.mp4", "video.avi", "video.mov", "video.mkv", "video.webm")


class FrameSource:
    """A view's frames: `num_frames`, `shape` (H, W) and `iter_frames()` of RGB uint8."""

    name: str

    @property
    def num_frames(self) -> int:
        raise NotImplementedError

    @property
    def shape(self) -> tuple[int, int]:
        raise NotImplementedError

    # The channel order `iter_raw` yields: "rgb" or "bgr".
    order = "rgb"

    def iter_raw(self) -> Iterator[np.ndarray]:
        """Frames (H, W, 3) uint8 in the source's own channel order (`order`)."""
        raise NotImplementedError

    def iter_frames(self, rgba: bool = False) -> Iterator[np.ndarray]:
        """RGB uint8 frames (H, W, 3), or RGBA (H, W, 4) when `rgba`."""
        code = self.conversion(rgba=rgba)
        for frame in self.iter_raw():
            yield frame if code is None else cv2.cvtColor(frame, code)

    def conversion(self, rgba: bool) -> int | None:
        """The cv2.cvtColor code from `iter_raw` frames to RGB (or RGBA); None if none."""
        if self.order == "rgb":
            return cv2.COLOR_RGB2RGBA if rgba else None
        return cv2.COLOR_BGR2RGBA if rgba else cv2.COLOR_BGR2RGB


class ArrayFrames(FrameSource):
    """Frames held in memory, (T, H, W, 3) uint8 RGB."""

    def __init__(self, frames: Any, name: str = "frames"):
        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[0] < 1:
            raise InputError(
                f"{name}: frames must be a (T, H, W, 3) array, got shape {list(frames.shape)}"
            )
        if frames.dtype != np.uint8:
            raise InputError(f"{name}: frames must be uint8 RGB, got {frames.dtype}")
        self.frames, self.name = frames, name

    @property
    def num_frames(self) -> int:
        return self.frames.shape[0]

    @property
    def shape(self) -> tuple[int, int]:
        return self.frames.shape[1], self.frames.shape[2]

    def iter_raw(self) -> Iterator[np.ndarray]:
        yield from self.frames


class VideoFrames(FrameSource):
    """A video file read with OpenCV, frame by frame. Its length is counted once, by decoding."""

    def __init__(self, path: Path):
        self.path, self.name = Path(path), str(path)
        cap = cv2.VideoCapture(str(self.path))
        try:
            if not cap.isOpened():
                raise InputError(f"{self.path}: cannot open video (unknown format or codec)")
            ok, frame = cap.read()
            if not ok or frame is None:
                raise InputError(f"{self.path}: video has no readable frames")
            self._shape = frame.shape[:2]
            count = 1
            while cap.grab():
                count += 1
        finally:
            cap.release()
        self._count = count

    @property
    def num_frames(self) -> int:
        return self._count

    @property
    def shape(self) -> tuple[int, int]:
        return self._shape

    order = "bgr"

    def iter_raw(self) -> Iterator[np.ndarray]:
        cap = cv2.VideoCapture(str(self.path))
        try:
            for t in range(self._count):
                ok, frame = cap.read()
                if not ok or frame is None:
                    raise InputError(
                        f"{self.path}: video ends early, at frame {t} of {self._count}"
                    )
                if frame.shape[:2] != self._shape:
                    raise InputError(f"{self.path}: frame {t} changes size")
                yield frame
        finally:
            cap.release()


def _read_image(path: Path) -> np.ndarray | None:
    data = np.fromfile(str(path), np.uint8)
    return cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None


class FolderFrames(FrameSource):
    """A folder of images in natural name order (`2.png` before `10.png`)."""

    def __init__(self, folder: Path):
        self.folder, self.name = Path(folder), str(folder)
        files = sorted(
            (p for p in self.folder.iterdir() if not p.name.startswith(".")),
            key=lambda p: natural_key(p.name),
        )
        for p in files:
            if p.is_dir() or p.suffix.lower() not in IMAGE_SUFFIXES:
                raise InputError(f"{p}: not an image (frames/ must hold only images)")
        if not files:
            raise InputError(f"{self.folder}: no images")
        self.files = files
        first = _read_image(files[0])
        if first is None:
            raise InputError(f"{files[0]}: cannot read image")
        self._shape = first.shape[:2]
        for p in files[1:]:
            # Header-only check of each image's size would need a decoder per format; decoding
            # the whole folder once is what validation costs here.
            img = _read_image(p)
            if img is None:
                raise InputError(f"{p}: cannot read image")
            if img.shape[:2] != self._shape:
                h, w = self._shape
                got = f"{img.shape[1]}x{img.shape[0]}"
                raise InputError(f"{p}: size {got} differs from the first frame's {w}x{h}")

    @property
    def num_frames(self) -> int:
        return len(self.files)

    @property
    def shape(self) -> tuple[int, int]:
        return self._shape

    order = "bgr"

    def iter_raw(self) -> Iterator[np.ndarray]:
        for p in self.files:
            img = _read_image(p)
            if img is None:
                raise InputError(f"{p}: cannot read image")
            if img.shape[:2] != self._shape:
                raise InputError(f"{p}: image changed size since the folder was loaded")
            yield img


@dataclass
class Sequence:
    """Synchronised views of an arm (or both arms, `arm="both"`): frames, cameras, initial
    pose (J, 3) mm (J = 3, or 6: the right arm then the left), truth (T, J, 3) or None."""

    views: list[FrameSource]
    cameras: list[Camera]
    init: np.ndarray
    truth: np.ndarray | None = None
    arm: str = "right"
    name: str = "sequence"
    path: Path | None = None
    # Each view's weight in the likelihood (None: all 1); per sequence, so sequences with
    # different weights share one compiled program.
    view_weights: np.ndarray | None = None
    # Per view None or (T, MAX_PEOPLE, 2, 3, 3) float32 detections (`data.keypoints`).
    keypoints: list[np.ndarray | None] | None = None
    # The torso's points at frame 0, (4, 3) mm, and which init.json gave (`torso_from_init`;
    # None: the shoulders of `init` alone).
    torso: tuple[np.ndarray, np.ndarray] | None = None

    def __post_init__(self):
        check_arm(self.arm)
        if not self.views:
            raise InputError(f"{self.name}: no views")
        if len(self.cameras) != len(self.views):
            raise InputError(
                f"{self.name}: {len(self.views)} views but {len(self.cameras)} cameras"
            )
        counts = [v.num_frames for v in self.views]
        if len(set(counts)) > 1:
            detail = ", ".join(f"{v.name}: {c}" for v, c in zip(self.views, counts, strict=True))
            raise InputError(f"{self.name}: views differ in length ({detail})")
        for view, cam in zip(self.views, self.cameras, strict=True):
            h, w = view.shape
            if (w, h) != cam.size:
                cw, ch = cam.size
                raise InputError(f"{view.name}: frames are {w}x{h} but the camera says {cw}x{ch}")
        if self.truth is not None:
            truth = np.asarray(self.truth, np.float64)
            joints = len(joint_names(self.arm))
            if truth.ndim != 3 or truth.shape[1:] != (joints, 3):
                raise InputError(
                    f"{self.name}: truth must be (T, {joints}, 3), got shape {list(truth.shape)}"
                )
            if truth.shape[0] != counts[0]:
                raise InputError(
                    f"{self.name}: truth has {truth.shape[0]} frames but the video has {counts[0]}"
                )
            self.truth = truth
        if self.view_weights is None:
            self.view_weights = np.ones(len(self.views))
        weights = np.asarray(self.view_weights, np.float64)
        if weights.shape != (len(self.views),) or not np.all(np.isfinite(weights) & (weights >= 0)):
            raise InputError(f"{self.name}: view_weights must be one number >= 0 per view")
        self.view_weights = weights
        if self.keypoints is not None:
            if len(self.keypoints) != len(self.views):
                raise InputError(
                    f"{self.name}: keypoints for {len(self.keypoints)} views, not {len(self.views)}"
                )
            shape = (counts[0], MAX_PEOPLE, 2, 3, 3)
            for view, kp in zip(self.views, self.keypoints, strict=True):
                if kp is not None and kp.shape != shape:
                    raise InputError(f"{view.name}: keypoints must be {shape}, got {kp.shape}")
            if all(kp is None for kp in self.keypoints):
                self.keypoints = None

    @property
    def has_keypoints(self) -> bool:
        """Whether some view has keypoints (then they are evidence beside the images)."""
        return self.keypoints is not None

    def torso_points(self) -> tuple[np.ndarray, np.ndarray]:
        """(points (4, 3), known (4,)) of the torso at frame 0 (`torso_from_init`)."""
        if self.torso is not None:
            return self.torso
        return torso_from_init(self.init, self.arm, f"{self.name} init")

    @property
    def has_torso(self) -> bool:
        """Whether init.json holds a torso point beside the arm's shoulder (both arms
        always do): the shoulder can hang on a tracked torso."""
        return bool(self.torso_points()[1][1:].any())

    def without_keypoints(self) -> Sequence:
        """The same sequence, its keypoints ignored (`--no-keypoints`)."""
        return replace(self, keypoints=None)

    def untangled_in_time(self) -> Sequence:
        """The same sequence, each view's left/right swaps of the detector untangled over
        the whole recording (`swaps.untangle_in_time`), frame 0 anchored at the initial
        pose's projection."""
        if self.keypoints is None:
            return self
        arms = np.asarray(self.init, np.float64).reshape(-1, 3, 3)
        out = []
        for cam, kp in zip(self.cameras, self.keypoints, strict=True):
            if kp is None:
                out.append(None)
                continue
            anchor = np.zeros((2, 3, 3))
            uv, visible = project_points(cam, arms)
            anchor[: len(arms), :, :2] = uv
            anchor[: len(arms), :, 2] = visible
            out.append(untangle_in_time(kp, anchor).astype(np.float32))
        return replace(self, keypoints=out)

    def keypoint_chunk(self, start: int, size: int) -> np.ndarray:
        """(size, V, MAX_PEOPLE, 2, 3, 3) keypoints of frames start.. (zeros past the end
        and in views without keypoints: nothing detected)."""
        out = np.zeros((size, self.num_views, MAX_PEOPLE, 2, 3, 3), np.float32)
        for v, kp in enumerate(self.keypoints or ()):
            if kp is not None:
                part = kp[start : start + size]
                out[: len(part), v] = part
        return out

    @classmethod
    def from_arrays(
        cls,
        frames: Any,
        cameras: Any,
        init: Any,
        truth: Any = None,
        arm: str = "right",
        name: str = "sequence",
        keypoints: Any = None,
    ) -> Sequence:
        """A sequence in memory: frames (T, H, W, 3) uint8 RGB or a list of such per view;
        cameras a Camera (or camera.json dict) or a list per view; init (J, 3) mm or
        init.json's dict; truth (T, J, 3) mm or None; keypoints None, or per view None or
        (T, J, 3) [u, v, conf] in joint order (pixels of that view; conf 0: not detected);
        J = 3, or 6 with `arm="both"` (the right arm's joints, then the left's)."""
        check_arm(arm)
        if isinstance(frames, (list, tuple)):
            views = [ArrayFrames(f, f"{name} view {i}") for i, f in enumerate(frames)]
        else:
            views = [ArrayFrames(frames, name)]
        if isinstance(cameras, (list, tuple)) and not isinstance(cameras, Camera):
            cams = [as_camera(c, f"{name} camera {i}") for i, c in enumerate(cameras)]
        else:
            cams = [as_camera(cameras, f"{name} camera")]
        pose = pose_from_init(init, arm, f"{name} init")
        torso = torso_from_init(init, arm, f"{name} init")
        if truth is not None:
            truth = np.asarray(truth, np.float64)
            if not np.all(np.isfinite(truth)):
                raise InputError(f"{name}: truth holds a non-finite value")
        kps = None
        if keypoints is not None:
            if not isinstance(keypoints, (list, tuple)):
                keypoints = [keypoints]
            if len(keypoints) != len(views):
                raise InputError(f"{name}: keypoints for {len(keypoints)} views, not {len(views)}")
            kps = [
                None
                if kp is None
                else from_array(
                    kp,
                    views[0].num_frames,
                    cams[i].size,
                    f"{name} keypoints {i}",
                    arms=len(sides(arm)),
                )
                for i, kp in enumerate(keypoints)
            ]
        return cls(views, cams, pose, truth, arm, name, keypoints=kps, torso=torso)

    @property
    def num_frames(self) -> int:
        return self.views[0].num_frames

    @property
    def num_views(self) -> int:
        return len(self.views)

    @property
    def padded_shape(self) -> tuple[int, int]:
        """(H, W) holding every view: views are zero-padded to it, bottom and right."""
        return max(v.shape[0] for v in self.views), max(v.shape[1] for v in self.views)

    def iter_frames(self) -> Iterator[np.ndarray]:
        """(V, H, W, 3) uint8 RGB per frame, views zero-padded to `padded_shape`."""
        height, width = self.padded_shape
        for frames in zip(*(v.iter_frames() for v in self.views), strict=True):
            out = np.zeros((len(frames), height, width, 3), np.uint8)
            for i, f in enumerate(frames):
                out[i, : f.shape[0], : f.shape[1]] = f
            yield out

    def reader(self) -> FrameReader:
        """Reads packed frames, in order, straight into caller-owned buffers."""
        return FrameReader(self)

    def packed_chunks(self, size: int) -> Iterator[tuple[int, np.ndarray]]:
        """(n, chunk) pairs: frame 0 alone, then `size` frames at a time, the last chunk
        zero-padded; each chunk (size, V, H, W) uint32 is a fresh 64-byte aligned buffer."""
        reader = self.reader()
        first = aligned_empty((1, self.num_views, *self.padded_shape), np.uint32)
        yield reader.read(first), first
        while True:
            chunk = aligned_empty((size, self.num_views, *self.padded_shape), np.uint32)
            n = reader.read(chunk)
            if n == 0:
                return
            yield n, chunk


class FrameReader:
    """Packed frames of a sequence, read in order into buffers the caller owns.

    `read(out)` fills `out` ((n, V, H, W) uint32) with the next n frames, each converted
    from its source straight into place (one pass over its pixels), zero-pads what is left
    and returns how many frames it read. Aligned buffers let `jax.device_put` on a CPU use
    them in place instead of copying.
    """

    def __init__(self, seq: Sequence):
        self.height, self.width = seq.padded_shape
        self.codes = [v.conversion(rgba=True) for v in seq.views]
        self.padded = any(v.shape != seq.padded_shape for v in seq.views)
        self.frames = zip(*(v.iter_raw() for v in seq.views), strict=True)

    def read(self, out: np.ndarray) -> int:
        if self.padded:
            out.fill(0)
        count = 0
        for views in self.frames:
            for v, (f, code) in enumerate(zip(views, self.codes, strict=True)):
                h, w = f.shape[:2]
                dst = out[count, v].view(np.uint8).reshape(self.height, self.width, 4)
                if (h, w) == (self.height, self.width) and dst.flags.c_contiguous:
                    cv2.cvtColor(f, code, dst=dst)
                else:
                    dst[:h, :w] = cv2.cvtColor(f, code)
            count += 1
            if count == out.shape[0]:
                break
        if count < out.shape[0]:
            out[count:] = 0
        return count


def aligned_empty(shape: tuple[int, ...], dtype, alignment: int = 64) -> np.ndarray:
    """An uninitialised array whose data starts on an `alignment`-byte boundary."""
    nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
    raw = np.empty(nbytes + alignment, np.uint8)
    offset = (-raw.ctypes.data) % alignment
    return raw[offset : offset + nbytes].view(dtype).reshape(shape)


def _frame_source(folder: Path) -> FrameSource:
    videos = [folder / n for n in VIDEO_NAMES if (folder / n).exists()]
    frames_dir = folder / "frames"
    if videos and frames_dir.exists():
        raise InputError(f"{folder}: holds both {videos[0].name} and frames/; keep one")
    if len(videos) > 1:
        raise InputError(f"{folder}: holds several videos ({videos[0].name}, {videos[1].name})")
    if videos:
        return VideoFrames(videos[0])
    if frames_dir.is_dir():
        return FolderFrames(frames_dir)
    raise InputError(f"{folder}: no video.mp4 or frames/ folder")


def is_sequence_folder(path: Path) -> bool:
    return (Path(path) / "init.json").is_file()


def view_folders(folder: Path) -> list[Path]:
    """A sequence's view folders: `cam0/`, `cam1/`, ... in natural order, or the folder itself."""
    cams = sorted(
        (
            p
            for p in folder.iterdir()
            if p.is_dir() and p.name.startswith("cam") and p.name[3:].isdigit()
        ),
        key=lambda p: natural_key(p.name),
    )
    has_top = any((folder / n).exists() for n in VIDEO_NAMES) or (folder / "frames").exists()
    if cams and has_top:
        raise InputError(f"{folder}: holds both a top-level video (or frames/) and cam*/ folders")
    return cams or [folder]


def check_arm(arm: str) -> None:
    if arm not in ARMS:
        raise InputError(f"arm: must be 'right', 'left' or 'both', got {arm!r}")


def load_cameras(
    path: str | os.PathLike,
    arm: str = "right",
    skeleton: str | None = None,
    keypoints: bool = False,
) -> tuple[list[str], list[Camera], list[np.ndarray | None] | None]:
    """The view names (`cam0`, ... ; a single view at the top is `cam0`), cameras and, with
    `keypoints`, each view's keypoints of a sequence folder which need not hold init.json
    yet (`hjm init`); each view's frames are opened once. With `keypoints`, InputError
    when no view has any."""
    folder = Path(path)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder")
    view_dirs = view_folders(folder)
    sources: list[FrameSource | None] = []
    for d in view_dirs:
        try:
            sources.append(_frame_source(d))
        except InputError:
            sources.append(None)  # no frames yet: the camera file must give the size
    sizes = [None if v is None else (v.shape[1], v.shape[0]) for v in sources]
    names = ["cam0"] if view_dirs == [folder] else [d.name for d in view_dirs]
    cameras = sequence_cameras(folder, view_dirs, sizes)
    if not keypoints:
        return names, cameras, None
    found = []
    for d, v in zip(view_dirs, sources, strict=True):
        v = v or _frame_source(d)  # keypoints are checked against the frames: a view needs them
        found.append(view_keypoints(d, arm, v.num_frames, (v.shape[1], v.shape[0]), skeleton))
    if all(k is None for k in found):
        raise InputError(f"{folder}: no keypoints.csv or keypoints/ beside any view")
    return names, cameras, found


def load_sequence(
    path: str | os.PathLike,
    arm: str = "right",
    skeleton: str | None = None,
    keypoints: bool = True,
) -> Sequence:
    """Load a SPEC sequence folder (single view at its top, or `cam0/`, `cam1/`, ...), with
    each view's keypoints where it has them, unless `keypoints` is False (`skeleton`: the
    order of OpenPose-style JSON keypoints, else implied by their count)."""
    folder = Path(path)
    check_arm(arm)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder")
    if not (folder / "init.json").is_file():
        raise InputError(f"{folder}: no init.json (not a sequence folder)")
    data = read_json(folder / "init.json")
    init = pose_from_init(data, arm, str(folder / "init.json"))
    torso = torso_from_init(data, arm, str(folder / "init.json"))
    view_dirs = view_folders(folder)
    views = [_frame_source(d) for d in view_dirs]
    sizes = [(v.shape[1], v.shape[0]) for v in views]
    cameras = sequence_cameras(folder, view_dirs, sizes)
    truth = read_joint_csv(folder / "truth.csv", arm) if (folder / "truth.csv").exists() else None
    detections = None
    if keypoints:
        detections = [
            view_keypoints(d, sides(arm)[0], v.num_frames, size, skeleton)
            for d, v, size in zip(view_dirs, views, sizes, strict=True)
        ]
    return Sequence(
        views, cameras, init, truth, arm, folder.name, folder, keypoints=detections, torso=torso
    )
