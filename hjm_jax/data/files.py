"""Files: camera.json, init.json, joint CSVs, atomic writes. NumPy and the standard library only.

Every reader validates what it reads and raises `InputError` with one line naming the file.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import re
import sys
import tempfile
from collections.abc import Iterator
from collections.abc import Sequence as Seq
from pathlib import Path
from typing import IO, Any

import numpy as np

from hjm_jax.errors import InputError
from hjm_jax.joints import joint_names, torso_names

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

AXES = ("x", "y", "z")
BONES = ((0, "upper arm"), (1, "forearm"))  # each arm's bones, by their parent joint


def natural_key(name: str) -> list:
    """Sort key putting `2.png` before `10.png`."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def read_json(path: str | os.PathLike) -> Any:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read ({e.__class__.__name__})") from None


def read_toml(path: str | os.PathLike) -> dict:
    """A TOML file's content; InputError naming the file when it is missing or malformed."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{path}: not valid TOML ({str(e).splitlines()[0]})") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.__class__.__name__})") from None


def pose_from_init(data: Any, arm: str = "right", where: str = "init") -> np.ndarray:
    """(3, 3) float64 pose from init.json's dict (or a (3, 3) array), validated; for
    `arm="both"` (6, 3), the right arm's joints then the left's. Other keys are ignored."""
    names = joint_names(arm)
    if isinstance(data, dict):
        missing = [n for n in names if n not in data]
        if missing:
            raise InputError(f"{where}: missing joint {missing[0]!r}")
        rows = [data[n] for n in names]
    else:
        rows = data
    try:
        pose = np.asarray(rows, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: joint positions must be numbers") from None
    if pose.shape != (len(names), 3):
        count = {3: "three", 6: "six"}[len(names)]
        raise InputError(f"{where}: need {count} joints of three coordinates (x, y, z) in mm")
    if not np.all(np.isfinite(pose)):
        raise InputError(f"{where}: a joint position is not finite")
    bones = [(s + j, s + j + 1, bone) for s in range(0, len(names), 3) for j, bone in BONES]
    for a, b, bone in bones:
        if np.linalg.norm(pose[a] - pose[b]) < 1.0:
            raise InputError(f"{where}: {names[a]} and {names[b]} coincide (zero {bone} length)")
    return pose


def torso_from_init(data: Any, arm: str = "right", where: str = "init") -> tuple:
    """(points (4, 3), known (4,)) of the torso's slots (`joints.torso_names`: the
    sequence's first arm's shoulder, the other shoulder, `neck`, `pelvis`) from init.json's
    dict; a pose array gives the shoulders alone. Validated like the joints."""
    pose = pose_from_init(data, arm, where)
    points, known = np.zeros((4, 3)), np.zeros(4, bool)
    points[0], known[0] = pose[0], True
    if arm == "both":
        points[1], known[1] = pose[3], True
    for slot, name in enumerate(torso_names(arm)):
        if known[slot] or not isinstance(data, dict) or name not in data:
            continue
        try:
            value = np.asarray(data[name], dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"{where}: {name} must be three numbers (x, y, z) in mm") from None
        if value.shape != (3,) or not np.all(np.isfinite(value)):
            raise InputError(f"{where}: {name} must be three finite numbers (x, y, z) in mm")
        points[slot], known[slot] = value, True
    for slot in range(1, 4):
        if known[slot] and np.linalg.norm(points[slot] - points[0]) < 1.0:
            raise InputError(f"{where}: a torso point coincides with the shoulder")
    return points, known


def load_init(path: str | os.PathLike, arm: str = "right") -> np.ndarray:
    return pose_from_init(read_json(path), arm, str(path))


def csv_header(arm: str = "right") -> list[str]:
    return ["frame"] + [f"{n}_{a}" for n in joint_names(arm) for a in AXES]


def read_csv_rows(path: Path) -> tuple[list[str], list[list[str]]]:
    """A CSV file's header (stripped) and all its rows (the header row first)."""
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read ({e.__class__.__name__})") from None
    if not rows:
        raise InputError(f"{path}: empty file")
    return [h.strip() for h in rows[0]], rows


def read_joint_csv(path: str | os.PathLike, arm: str = "right") -> np.ndarray:
    """(T, J, 3) joints (J = 3, or 6 for `arm="both"`) from a track or truth CSV; rows must
    be frames 0, 1, 2, ..."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    want = csv_header(arm)
    header, rows = read_csv_rows(path)
    missing = [h for h in want if h not in header]
    if missing:
        raise InputError(f"{path}: header lacks column {missing[0]!r}")
    cols = [header.index(h) for h in want]
    out = np.empty((len(rows) - 1, len(want)))
    for i, row in enumerate(rows[1:]):
        line = i + 2
        if len(row) < len(header):
            raise InputError(f"{path}: line {line} has {len(row)} fields, expected {len(header)}")
        for k, c in enumerate(cols):
            try:
                out[i, k] = float(row[c])
            except ValueError:
                raise InputError(
                    f"{path}: line {line}: {want[k]} is not a number ({row[c]!r})"
                ) from None
        if not np.all(np.isfinite(out[i])):
            raise InputError(f"{path}: line {line} holds a non-finite value")
        if out[i, 0] != i:
            raise InputError(
                f"{path}: line {line} is frame {row[cols[0]].strip()}, expected frame {i}"
            )
    if out.shape[0] == 0:
        raise InputError(f"{path}: no frames")
    return out[:, 1:].reshape(len(out), -1, 3)


def check_output_folder(out: Path, flag: str = "--out") -> None:
    """An output folder is created with any missing parents; refuse one that cannot be:
    a file in the way, or no permission to create it in its nearest existing folder."""
    if out.exists() and not out.is_dir():
        raise InputError(f"{flag} {out}: exists and is not a folder")
    base = out.absolute()
    while not base.exists():
        base = base.parent
    if not base.is_dir():
        raise InputError(f"{flag} {out}: {base} is a file, not a folder")
    if not out.exists() and not writable(base):
        raise InputError(f"{flag} {out}: cannot create folders in {base}")


def writable(folder: Path) -> bool:
    """Whether a file can be created in `folder`, by creating one and removing it: permission
    bits say nothing to root, nor about read-only or virtual file systems."""
    try:
        fd, probe = tempfile.mkstemp(prefix=".hjm-probe-", dir=folder)
    except OSError:
        return False
    os.close(fd)
    os.unlink(probe)
    return True


def output_file(path: str, flag: str, inputs: Seq[Path] = ()) -> Path:
    """Validate an output file path: its folder exists and is writable, it is not an input."""
    out = Path(path)
    parent = out.parent if str(out.parent) else Path(".")
    if out.is_dir():
        raise InputError(f"{flag} {out}: is a folder, expected a file name")
    if not parent.is_dir():
        raise InputError(f"{flag} {out}: folder {parent} does not exist")
    if not writable(parent):
        raise InputError(f"{flag} {out}: folder {parent} is not writable")
    resolved = out.resolve()
    for p in inputs:
        if Path(p).resolve() == resolved:
            raise InputError(f"{flag} {out}: is one of the inputs; refusing to overwrite it")
    return out


def umask_mode(directory: bool = False) -> int:
    """The mode a plainly created file (0o666) or folder (0o777) gets, less the umask;
    mkstemp and mkdtemp create theirs private, which renamed outputs must not stay."""
    mask = os.umask(0)
    os.umask(mask)
    return (0o777 if directory else 0o666) & ~mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """A temporary path beside `path`, renamed over it only on success (removed otherwise)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.stem}.", suffix=suffix or path.suffix, dir=path.parent
    )
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, umask_mode())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, mode: str = "w") -> Iterator[IO]:
    """An open file beside `path`, renamed over it only on success."""
    text = {} if "b" in mode else {"newline": "", "encoding": "utf-8"}
    with atomic_path(path, ".tmp") as tmp, open(tmp, mode, **text) as f:
        yield f


def write_joint_csv(path: str | os.PathLike, joints: np.ndarray, arm: str = "right") -> None:
    """Write (T, J, 3) joints (J = 3, or 6 for `arm="both"`) as SPEC's CSV, atomically."""
    joints = np.asarray(joints, np.float64)
    if joints.shape[1:] != (len(joint_names(arm)), 3):
        raise ValueError(f"joints of shape {joints.shape} for arm {arm!r}")
    joints = joints.reshape(len(joints), -1)
    with atomic_output(path) as f:
        f.write(",".join(csv_header(arm)) + "\n")
        for t, row in enumerate(joints):
            f.write(f"{t}," + ",".join(f"{v:.3f}" for v in row) + "\n")


def write_json(path: str | os.PathLike, data: Any) -> None:
    with atomic_output(path) as f:
        json.dump(data, f, indent=1, allow_nan=False)
        f.write("\n")
