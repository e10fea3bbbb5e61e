"""Keypoint files: 2D detections of any detector beside a view's camera.json (SPEC).

A view's keypoints are a (T, P, 2, 3, 3) float32 array: per frame, up to `MAX_PEOPLE` people,
each with two arms (0: the sequence's arm, 1: the other, which a detector may swap with it),
each arm's shoulder, elbow and wrist as [u, v, confidence]. Confidence 0 means not detected
(u and v are then 0). NumPy and the standard library only.

Two layouts are read: `keypoints.csv` (one person: `frame,right_shoulder_u,
right_shoulder_v,right_shoulder_conf,...`, the other arm's columns optional) and
`keypoints/`, one OpenPose-style JSON file per frame, whose keypoint order `--skeleton`
names (or the keypoint count implies).
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path

import numpy as np

from hjm_jax.data.files import natural_key, read_csv_rows
from hjm_jax.errors import InputError
from hjm_jax.joints import JOINTS, other_arm

# People kept per frame (the most confident arms); the filter picks, per frame and view,
# the one whose arm lies nearest the tracked arm. Fixed, so every sequence with keypoints
# shares one compiled program.
MAX_PEOPLE = 4

# Keypoint indices of (shoulder, elbow, wrist) per side, by skeleton.
SKELETONS = {
    "body25": {"right": (2, 3, 4), "left": (5, 6, 7)},  # OpenPose BODY_25, COCO-18
    "coco": {"right": (6, 8, 10), "left": (5, 7, 9)},  # COCO-17, HALPE-26, WholeBody
    "mediapipe": {"right": (12, 14, 16), "left": (11, 13, 15)},  # MediaPipe Pose (33)
}
SKELETON_OF_COUNT = {
    17: "coco",
    26: "coco",
    133: "coco",
    18: "body25",
    25: "body25",
    33: "mediapipe",
}


def keypoint_columns(arm: str) -> list[str]:
    """The CSV columns of one arm: `{arm}_shoulder_u, ..._v, ..._conf, ...`."""
    return [f"{arm}_{j}_{c}" for j in JOINTS for c in ("u", "v", "conf")]


def view_keypoints(
    folder: Path, arm: str, num_frames: int, size: tuple[int, int], skeleton: str | None = None
) -> np.ndarray | None:
    """A view folder's keypoints (T, P, 2, 3, 3), or None when it has none.

    `size` is the view's (width, height): a value outside the image by more than its size
    is bad input, as are a wrong number of frames and unreadable files.
    """
    folder = Path(folder)
    table, json_dir = folder / "keypoints.csv", folder / "keypoints"
    if table.exists() and json_dir.exists():
        raise InputError(f"{folder}: holds both keypoints.csv and keypoints/; keep one")
    if table.exists():
        out = read_keypoints_csv(table, arm)
        where = table
    elif json_dir.is_dir():
        out = read_openpose_folder(json_dir, arm, skeleton)
        where = json_dir
    else:
        return None
    if out.shape[0] != num_frames:
        raise InputError(
            f"{where}: {out.shape[0]} frames of keypoints but the video has {num_frames}"
        )
    check_in_image(out, size, str(where))
    return out


def check_in_image(kp: np.ndarray, size: tuple[int, int], where: str) -> None:
    """Detections more than the image's size outside it are bad input."""
    w, h = size
    seen = kp[..., 2] > 0
    u, v = kp[..., 0], kp[..., 1]
    far = seen & ((u < -w) | (u > 2 * w) | (v < -h) | (v > 2 * h))
    if far.any():
        t = int(np.argwhere(far)[0][0])
        raise InputError(
            f"{where}: frame {t}: a keypoint lies outside the {w}x{h} image by more than its size"
        )


def read_keypoints_csv(path: Path, arm: str) -> np.ndarray:
    """`keypoints.csv` -> (T, MAX_PEOPLE, 2, 3, 3); one person, the other arm where given."""
    header, rows = read_csv_rows(path)
    own = keypoint_columns(arm)
    missing = [c for c in ["frame", *own] if c not in header]
    if missing:
        raise InputError(f"{path}: header lacks column {missing[0]!r}")
    other = keypoint_columns(other_arm(arm))
    arms = [own] + ([other] if all(c in header for c in other) else [])
    cols = [[header.index(c) for c in names] for names in arms]
    frame_col = header.index("frame")
    out = np.zeros((len(rows) - 1, MAX_PEOPLE, 2, 3, 3), np.float32)
    for i, row in enumerate(rows[1:]):
        line = i + 2
        if len(row) < len(header):
            raise InputError(f"{path}: line {line} has {len(row)} fields, expected {len(header)}")
        if row[frame_col].strip() != str(i):
            raise InputError(
                f"{path}: line {line} is frame {row[frame_col].strip()!r}, expected {i}"
            )
        for a, arm_cols in enumerate(cols):
            values = [row[c].strip() for c in arm_cols]
            for j in range(3):
                u, v, c = values[3 * j : 3 * j + 3]
                out[i, 0, a, j] = _detection(u, v, c, f"{path}: line {line}")
    if out.shape[0] == 0:
        raise InputError(f"{path}: no frames")
    return out


def _detection(u: str, v: str, conf: str, where: str) -> tuple[float, float, float]:
    """[u, v, conf] of one CSV detection; empty fields or conf 0: not detected."""
    if not u or not v or not conf:
        return 0.0, 0.0, 0.0
    try:
        uf, vf, cf = float(u), float(v), float(conf)
    except ValueError:
        raise InputError(f"{where}: a keypoint is not a number ({u!r}, {v!r}, {conf!r})") from None
    return _checked(uf, vf, cf, where)


def _checked(u: float, v: float, conf: float, where: str) -> tuple[float, float, float]:
    if math.isnan(conf) or conf <= 0 or math.isnan(u) or math.isnan(v):
        return 0.0, 0.0, 0.0
    if not (math.isfinite(u) and math.isfinite(v) and math.isfinite(conf)):
        raise InputError(f"{where}: a keypoint holds a non-finite value")
    # Some detectors' scores exceed 1 (heatmap peaks): read as sure.
    return u, v, min(conf, 1.0)


def skeleton_of(count: int, skeleton: str | None, where: str) -> str:
    """The skeleton named, or the one a keypoint count implies."""
    if skeleton is not None:
        if skeleton not in SKELETONS:
            names = ", ".join(SKELETONS)
            raise InputError(f"--skeleton: must be one of {names}, got {skeleton!r}")
        needed = max(max(s) for s in SKELETONS[skeleton].values()) + 1
        if count < needed:
            raise InputError(f"{where}: {count} keypoints per person, {skeleton} needs {needed}")
        return skeleton
    if count not in SKELETON_OF_COUNT:
        raise InputError(
            f"{where}: {count} keypoints per person fits no known skeleton; give --skeleton"
        )
    return SKELETON_OF_COUNT[count]


def read_openpose_folder(folder: Path, arm: str, skeleton: str | None = None) -> np.ndarray:
    """`keypoints/` of OpenPose-style JSON, one file per frame in natural name order, ->
    (T, MAX_PEOPLE, 2, 3, 3): per frame the `MAX_PEOPLE` people with the most confident arms."""
    files = sorted(
        (p for p in folder.iterdir() if p.suffix.lower() == ".json" and not p.name.startswith(".")),
        key=lambda p: natural_key(p.name),
    )
    if not files:
        raise InputError(f"{folder}: no .json files")
    out = np.zeros((len(files), MAX_PEOPLE, 2, 3, 3), np.float32)
    layout = None
    for t, path in enumerate(files):
        people = _openpose_people(path)
        arms = []
        for flat in people:
            if len(flat) % 3:
                raise InputError(
                    f"{path}: pose_keypoints_2d holds {len(flat)} numbers, not triples"
                )
            count = len(flat) // 3
            if layout is None:
                layout = skeleton_of(count, skeleton, str(path))
            sides = SKELETONS[layout]
            if count <= max(max(s) for s in sides.values()):
                raise InputError(f"{path}: {count} keypoints per person, {layout} needs more")
            person = np.zeros((2, 3, 3), np.float32)
            for a, side in enumerate((arm, other_arm(arm))):
                for j, k in enumerate(sides[side]):
                    u, v, c = flat[3 * k : 3 * k + 3]
                    person[a, j] = _checked(u, v, c, str(path))
            arms.append(person)
        if arms:
            arms.sort(key=lambda p: -float(p[:, :, 2].sum()))
            kept = np.stack(arms[:MAX_PEOPLE])
            out[t, : len(kept)] = kept
    return out


def _openpose_people(path: Path) -> list[list[float]]:
    """The `pose_keypoints_2d` lists of one OpenPose JSON frame, as floats."""
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read ({e.__class__.__name__})") from None
    people = data.get("people") if isinstance(data, dict) else None
    if not isinstance(people, list):
        raise InputError(f"{path}: no 'people' list")
    out = []
    for person in people:
        flat = person.get("pose_keypoints_2d") if isinstance(person, dict) else None
        if not isinstance(flat, list):
            raise InputError(f"{path}: a person without a 'pose_keypoints_2d' list")
        try:
            out.append([float(x) for x in flat])
        except (TypeError, ValueError):
            raise InputError(
                f"{path}: pose_keypoints_2d holds a value that is not a number"
            ) from None
    return out


def from_array(kp, num_frames: int, size: tuple[int, int], where: str, arms: int = 1) -> np.ndarray:
    """`Sequence.from_arrays`' keypoints of one view, (T, 3 * arms, 3) [u, v, conf] in joint
    order (with two arms, the sequence's first arm then the other), -> (T, MAX_PEOPLE, 2, 3,
    3)."""
    try:
        a = np.asarray(kp, np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: keypoints must be numbers") from None
    if a.shape != (num_frames, 3 * arms, 3):
        raise InputError(
            f"{where}: keypoints must be (T, {3 * arms}, 3) [u, v, conf] with T = {num_frames}, "
            f"got shape {list(a.shape)}"
        )
    bad = np.isnan(a).any(-1) | ~(a[..., 2] > 0)
    if np.any(~np.isfinite(a[~bad])):
        raise InputError(f"{where}: keypoints hold a non-finite value")
    out = np.zeros((num_frames, MAX_PEOPLE, 2, 3, 3), np.float32)
    clean = np.where(bad[..., None], 0.0, a)
    clean[..., 2] = np.minimum(clean[..., 2], 1.0)
    out[:, 0, :arms] = clean.reshape(num_frames, arms, 3, 3)
    check_in_image(out, size, where)
    return out


def write_keypoints_csv(path: str | os.PathLike, kp: np.ndarray, arm: str) -> None:
    """(T, 2, 3, 3) keypoints of one person (this arm, the other) as `keypoints.csv`;
    undetected joints as empty fields."""
    header = ["frame", *keypoint_columns(arm), *keypoint_columns(other_arm(arm))]
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(header)
        for t, frame in enumerate(kp):
            row: list[str] = [str(t)]
            for u, v, c in frame.reshape(6, 3):
                row += [f"{u:.2f}", f"{v:.2f}", f"{c:.3f}"] if c > 0 else ["", "", "0"]
            w.writerow(row)


def write_openpose_folder(
    folder: str | os.PathLike, people: list[list[np.ndarray]], arm: str
) -> None:
    """Per frame a list of people, each (2, 3, 3) (this arm, the other), as BODY_25 JSON
    files `000000_keypoints.json`, ... (the other keypoints zero: not detected)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    sides = SKELETONS["body25"]
    for t, frame in enumerate(people):
        entries = []
        for person in frame:
            flat = np.zeros((25, 3))
            for a, side in enumerate((arm, other_arm(arm))):
                for j, k in enumerate(sides[side]):
                    flat[k] = person[a, j] if person[a, j, 2] > 0 else 0.0
            entries.append({"pose_keypoints_2d": [round(float(x), 3) for x in flat.ravel()]})
        with open(folder / f"{t:06d}_keypoints.json", "w", encoding="utf-8") as f:
            json.dump({"version": 1.3, "people": entries}, f)
