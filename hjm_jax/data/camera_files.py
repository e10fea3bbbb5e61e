"""Calibrations in the formats people already have, read and written.

- SPEC's `camera.json` (one view);
- OpenCV `FileStorage` YAML/XML (`camera.yaml`, `.yml`, `.xml`; one view): `camera_matrix`,
  `distortion_coefficients`, `R` or `rvec`, `t` or `tvec`, and `image_width`/`image_height`
  (as OpenCV's calibration sample writes them; without them the view's frames give the size);
- aniposelib's `calibration.toml` (a camera group: `[cam_0]`, `[cam_1]`, ... with `name`,
  `size`, `matrix`, `distortions`, `rotation` (Rodrigues) and `translation`), the views of a
  sequence in order, at its top.

Each reader turns its file into camera.json's dict and validates that with
`camera_from_dict`, so every format obeys the same rules and errors name the file.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from hjm_jax.data.calibration import Camera, camera_from_dict
from hjm_jax.data.files import atomic_output, atomic_path, read_json, read_toml, write_json
from hjm_jax.errors import InputError

OPENCV_SUFFIXES = (".yaml", ".yml", ".xml")
VIEW_FILES = ("camera.json",) + tuple(f"camera{s}" for s in OPENCV_SUFFIXES)
GROUP_FILE = "calibration.toml"

# Keys OpenCV's own tools and common scripts use, first the ones SPEC names.
_KEYS = {
    "K": ("camera_matrix", "cameraMatrix", "K"),
    "dist": ("distortion_coefficients", "dist_coeffs", "distCoeffs", "D", "dist"),
    "R": ("R", "rotation_matrix"),
    "rvec": ("rvec", "rotation_vector"),
    "t": ("t", "tvec", "T", "translation"),
    "width": ("image_width", "width"),
    "height": ("image_height", "height"),
}


def load_camera(path: str | os.PathLike, size: tuple[int, int] | None = None) -> Camera:
    """Read one view's calibration: camera.json, or OpenCV FileStorage YAML/XML (by suffix).

    `size` (width, height) fills in an OpenCV file's missing image size.
    """

    path = Path(path)
    if path.suffix.lower() in OPENCV_SUFFIXES:
        return camera_from_dict(read_opencv(path, size), str(path))
    return camera_from_dict(read_json(path), str(path))


def read_opencv(path: Path, size: tuple[int, int] | None = None) -> dict:
    """camera.json's dict from an OpenCV FileStorage file."""
    from hjm_jax.data.opencv import cv2

    if not path.is_file():
        raise InputError(f"{path}: file not found")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError):  # a parse error surfaces as either
        raise InputError(f"{path}: not an OpenCV FileStorage YAML/XML file") from None
    try:
        if not fs.isOpened():
            raise InputError(f"{path}: not an OpenCV FileStorage YAML/XML file")
        found = {}
        for field, names in _KEYS.items():
            for name in names:
                node = fs.getNode(name)
                if node.empty() or node.isNone():
                    continue
                value = _node_value(node)
                if value is None:
                    raise InputError(f"{path}: {name} is not a number or a matrix")
                found[field] = value
                break
    finally:
        fs.release()
    if "K" not in found:
        raise InputError(f"{path}: missing camera_matrix")
    if "t" not in found:
        raise InputError(f"{path}: missing t (or tvec)")
    if "width" not in found or "height" not in found:
        if size is None:
            raise InputError(f"{path}: missing image_width/image_height")
        found["width"], found["height"] = size
    data: dict[str, Any] = {
        "width": _whole(found["width"]),
        "height": _whole(found["height"]),
        "K": np.asarray(found["K"]).tolist(),
        "t": np.asarray(found["t"]).reshape(-1).tolist(),
    }
    if "dist" in found:
        data["dist"] = _five(np.asarray(found["dist"]).reshape(-1), path)
    if "R" in found:
        data["R"] = np.asarray(found["R"]).tolist()
    if "rvec" in found:
        data["rvec"] = np.asarray(found["rvec"]).reshape(-1).tolist()
    return data


def _node_value(node) -> Any:
    """A FileStorage node as a float or an array: an `opencv-matrix`, a plain (nested)
    sequence, or a map of `rows`, `cols` and `data`; None if it is none of these."""
    from hjm_jax.data.opencv import cv2

    if node.isInt() or node.isReal():
        return node.real()
    if node.isSeq():
        items = [_node_value(node.at(i)) for i in range(node.size())]
        if any(v is None for v in items):
            return None
        try:
            return np.asarray(items, np.float64)
        except ValueError:  # ragged
            return None
    if node.isMap():
        data = node.getNode("data")
        if data.isSeq() and not data.empty() and node.getNode("dt").empty():
            values = _node_value(data)
            rows, cols = node.getNode("rows"), node.getNode("cols")
            if values is None or rows.empty() or cols.empty():
                return None
            shape = (int(rows.real()), int(cols.real()))
            return values.reshape(shape) if values.size == shape[0] * shape[1] else None
        try:
            value = node.mat()
        except cv2.error:
            return None
        return None if value is None else np.asarray(value, np.float64)
    return None


def _whole(value: Any) -> Any:
    value = float(value)
    return int(value) if value == int(value) else value


def _five(dist: np.ndarray, path: Path) -> list[float]:
    """OpenCV's 4, 5, 8, 12 or 14 coefficients: the first five, if the rest are zero."""
    if dist.size > 5 and np.any(dist[5:] != 0):
        raise InputError(
            f"{path}: distortion has {dist.size} coefficients; only k1, k2, p1, p2, k3 are "
            "supported (the rational and thin-prism terms must be zero)"
        )
    return dist[:5].tolist()


def read_group(path: str | os.PathLike) -> list[tuple[str, dict]]:
    """(name, camera.json dict) per camera of an aniposelib calibration.toml, in file order."""

    path = Path(path)
    data = read_toml(path)
    cams = []
    for key, table in data.items():
        if key == "metadata" or not isinstance(table, dict):
            continue
        where = f"{path} [{key}]"
        for field in ("size", "matrix", "rotation", "translation"):
            if field not in table:
                raise InputError(f"{where}: missing {field!r}")
        size = table["size"]
        if not isinstance(size, list) or len(size) != 2:
            raise InputError(f"{where}: size must be [width, height]")
        cams.append(
            (
                str(table.get("name", key)),
                {
                    "width": size[0],
                    "height": size[1],
                    "K": table["matrix"],
                    "dist": table.get("distortions", [0.0] * 5),
                    "rvec": table["rotation"],
                    "t": table["translation"],
                },
            )
        )
    if not cams:
        raise InputError(f"{path}: no cameras (tables like [cam_0])")
    return cams


def group_cameras(path: str | os.PathLike) -> list[tuple[str, Camera]]:
    """The validated cameras of a calibration.toml, with their names."""
    return [(name, camera_from_dict(d, f"{path} camera {name!r}")) for name, d in read_group(path)]


def view_camera_file(folder: Path) -> Path | None:
    """The one camera file of a view folder, or None; two of them are an error."""
    present = [folder / n for n in VIEW_FILES if (folder / n).is_file()]
    if len(present) > 1:
        raise InputError(f"{folder}: holds {present[0].name} and {present[1].name}; keep one")
    return present[0] if present else None


def sequence_cameras(
    folder: Path, view_dirs: list[Path], sizes: list[tuple[int, int]]
) -> list[Camera]:
    """The cameras of a sequence's views: each view's own camera file, or, for all views at
    once, a calibration.toml at the sequence's top (matched to cam*/ folders by name when
    its names are theirs, else in order)."""
    group = folder / GROUP_FILE
    own = [view_camera_file(d) for d in view_dirs]
    if not group.is_file():
        for d, f in zip(view_dirs, own, strict=True):
            if f is None:
                raise InputError(f"{d}: no camera.json (or camera.yaml/.xml, or {GROUP_FILE})")
        return [load_camera(f, s) for f, s in zip(own, sizes, strict=True)]
    clash = next((f for f in own if f is not None), None)
    if clash is not None:
        raise InputError(f"{folder}: holds {GROUP_FILE} and {clash.relative_to(folder)}; keep one")
    cams = group_cameras(group)
    if len(cams) != len(view_dirs):
        raise InputError(
            f"{group}: has {len(cams)} cameras but the sequence has {len(view_dirs)} views"
        )
    by_name = dict(cams)
    names = [d.name for d in view_dirs]
    if len(by_name) == len(cams) and set(by_name) == set(names) and view_dirs[0] != folder:
        return [by_name[n] for n in names]
    return [c for _, c in cams]


def write_camera(path: str | os.PathLike, camera: Camera) -> None:
    """Write one view as camera.json or, by suffix, OpenCV FileStorage YAML/XML; atomically."""

    path = Path(path)
    if path.suffix.lower() not in OPENCV_SUFFIXES:
        write_json(path, camera.to_dict())
        return
    from hjm_jax.data.opencv import cv2

    with atomic_path(path) as tmp:
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", int(camera.width))
        fs.write("image_height", int(camera.height))
        fs.write("camera_matrix", np.asarray(camera.K, np.float64))
        fs.write("distortion_coefficients", np.asarray(camera.dist, np.float64).reshape(1, 5))
        fs.write("R", np.asarray(camera.R, np.float64))
        fs.write("t", np.asarray(camera.t, np.float64).reshape(3, 1))
        fs.release()


def write_group(path: str | os.PathLike, cameras: list[Camera], names: list[str]) -> None:
    """Write an aniposelib calibration.toml of `cameras` (in order), atomically."""
    from hjm_jax.data.opencv import cv2

    def row(values) -> str:
        return "[ " + ", ".join(repr(float(v)) for v in values) + ",]"

    lines = []
    for i, (cam, name) in enumerate(zip(cameras, names, strict=True)):
        rvec = cv2.Rodrigues(np.asarray(cam.R, np.float64))[0].reshape(3)
        lines += [
            f"[cam_{i}]",
            f'name = "{name}"',
            f"size = [ {int(cam.width)}, {int(cam.height)},]",
            "matrix = [ " + ", ".join(row(r) for r in np.asarray(cam.K)) + ",]",
            f"distortions = {row(cam.dist)}",
            f"rotation = {row(rvec)}",
            f"translation = {row(cam.t)}",
            "",
        ]
    lines += ["[metadata]", "adjusted = true", "error = 0.0", ""]
    with atomic_output(path) as f:
        f.write("\n".join(lines))
