"""Calibrations in OpenCV FileStorage YAML/XML and aniposelib's calibration.toml: round trips,
the files other tools write, sequences that carry them, and their bad forms."""

import json
import shutil

import numpy as np
import pytest
from test_io import make_folder

import hjm_jax as hjm
from hjm_jax.data.calibration import Camera
from hjm_jax.data.camera_files import load_camera, write_camera, write_group
from hjm_jax.data.opencv import cv2
from hjm_jax.errors import InputError

CAM = Camera(
    K=np.array([[812.5, 0.7, 331.25], [0.0, 808.0, 236.5], [0.0, 0.0, 1.0]]),
    dist=np.array([-0.21, 0.05, 1e-3, -2e-3, 0.01]),
    R=cv2.Rodrigues(np.array([0.3, -1.1, 0.2]))[0],
    t=np.array([120.0, -40.0, 3600.0]),
    width=640,
    height=480,
)


def _same(a: Camera, b: Camera, tol=1e-9):
    for x, y in zip(a[:4], b[:4], strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=tol, rtol=0)
    assert a.size == b.size


@pytest.mark.parametrize("suffix", [".json", ".yaml", ".yml", ".xml"])
def test_write_then_read_is_the_same_camera(tmp_path, suffix):
    path = tmp_path / f"camera{suffix}"
    write_camera(path, CAM)
    _same(load_camera(path), CAM)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary file left


def test_opencv_files_as_other_tools_write_them(tmp_path):
    rvec, _ = cv2.Rodrigues(CAM.R)
    path = tmp_path / "calib.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", CAM.K)
    fs.write("distortion_coefficients", np.r_[CAM.dist, 0.0, 0.0, 0.0].reshape(8, 1))
    fs.write("rvec", rvec)
    fs.write("tvec", CAM.t.reshape(3, 1))
    fs.release()
    with pytest.raises(InputError, match="image_width"):
        load_camera(path)  # no size in the file and none given
    _same(load_camera(path, size=(640, 480)), CAM, tol=1e-9)
    # plain YAML sequences and rows/cols/data maps, no !!opencv-matrix tags
    plain = tmp_path / "plain.yml"
    plain.write_text(
        "%YAML:1.0\nimage_width: 640\nimage_height: 480\n"
        "camera_matrix:\n  rows: 3\n  cols: 3\n  data: "
        + json.dumps(CAM.K.ravel().tolist())
        + "\ndistortion_coefficients: "
        + json.dumps(CAM.dist.tolist())
        + "\nR: "
        + json.dumps(CAM.R.tolist())
        + "\nt: "
        + json.dumps(CAM.t.tolist())
        + "\n"
    )
    _same(load_camera(plain), CAM)


def test_bad_opencv_files_are_refused_naming_the_file(tmp_path):
    rational = tmp_path / "rational.yaml"
    fs = cv2.FileStorage(str(rational), cv2.FILE_STORAGE_WRITE)
    for key, value in CAM.to_dict().items():
        if key not in ("dist",):
            fs.write({"K": "camera_matrix"}.get(key, key), np.asarray(value, float))
    fs.write("distortion_coefficients", np.r_[CAM.dist, 0.1, 0.0, 0.0])
    fs.release()
    with pytest.raises(InputError, match="rational.yaml: distortion has 8"):
        load_camera(rational)
    broken = tmp_path / "broken.xml"
    broken.write_text("<opencv_storage><camera_matrix>1 2</")
    with pytest.raises(InputError, match="broken.xml: not an OpenCV FileStorage"):
        load_camera(broken)
    not_rotation = tmp_path / "notrot.yaml"
    write_camera(not_rotation, CAM._replace(R=2.0 * CAM.R))
    with pytest.raises(InputError, match="notrot.yaml: R is not a rotation"):
        load_camera(not_rotation)


ANIPOSE = """[cam_0]
name = "{n0}"
size = [ 320, 240,]
matrix = [ [ 812.5, 0.0, 331.25,], [ 0.0, 808.0, 236.5,], [ 0.0, 0.0, 1.0,],]
distortions = [ -0.21, 0.05, 0.001, -0.002, 0.01,]
rotation = [ 0.0, 0.0, 0.0,]
translation = [ 0.0, 0.0, 3000.0,]

[cam_1]
name = "{n1}"
size = [ 320, 240,]
matrix = [ [ 700.0, 0.0, 320.0,], [ 0.0, 700.0, 240.0,], [ 0.0, 0.0, 1.0,],]
distortions = [ 0.0, 0.0, 0.0, 0.0, 0.0,]
rotation = [ 0.0, 0.7, 0.0,]
translation = [ -1500.0, 0.0, 3200.0,]

[metadata]
adjusted = false
error = 0.0
"""


def test_calibration_toml_gives_a_sequence_its_cameras(tmp_path, scene_sequence):
    frames, cam, truth = scene_sequence
    seq = make_folder(tmp_path / "seq", frames[:3], cam, truth[:3], kind="cam", views=2)
    for d in ("cam0", "cam1"):
        (seq / d / "camera.json").unlink()
    # aniposelib's own layout, names that are not the folders': taken in order
    (seq / "calibration.toml").write_text(ANIPOSE.format(n0="A", n1="B"))
    loaded = hjm.load_sequence(seq)
    assert loaded.cameras[0].K[0, 0] == 812.5 and loaded.cameras[1].K[0, 0] == 700.0
    np.testing.assert_allclose(loaded.cameras[1].R, cv2.Rodrigues(np.array([0.0, 0.7, 0.0]))[0])
    # names that are the folders': matched by name, whatever the file's order
    (seq / "calibration.toml").write_text(ANIPOSE.format(n0="cam1", n1="cam0"))
    loaded = hjm.load_sequence(seq)
    assert loaded.cameras[0].K[0, 0] == 700.0 and loaded.cameras[1].K[0, 0] == 812.5
    # a view's own file beside the group file is ambiguous
    shutil.copy(seq / "calibration.toml", tmp_path / "keep.toml")
    (seq / "cam1" / "camera.json").write_text(json.dumps(cam.to_dict()))
    with pytest.raises(InputError, match="holds calibration.toml and cam1/camera.json"):
        hjm.load_sequence(seq)
    (seq / "cam1" / "camera.json").unlink()
    (seq / "calibration.toml").write_text(ANIPOSE.split("[cam_1]")[0])
    with pytest.raises(InputError, match="has 1 cameras but the sequence has 2 views"):
        hjm.load_sequence(seq)


def test_calibration_toml_round_trip(tmp_path):
    other = CAM._replace(t=np.array([-900.0, 10.0, 4000.0]), width=800, height=600)
    path = tmp_path / "calibration.toml"
    write_group(path, [CAM, other], ["cam0", "cam1"])
    from hjm_jax.data.camera_files import group_cameras

    (n0, c0), (n1, c1) = group_cameras(path)
    assert (n0, n1) == ("cam0", "cam1")
    _same(c0, CAM)  # the full matrix is written: a skew survives too
    _same(c1, other)


def test_view_folders_take_yaml_in_place_of_json(tmp_path, scene_sequence):
    frames, cam, truth = scene_sequence
    seq = make_folder(tmp_path / "seq", frames[:3], cam, truth[:3])
    reference = hjm.load_sequence(seq).cameras[0]
    (seq / "camera.json").unlink()
    write_camera(seq / "camera.xml", reference)
    _same(hjm.load_sequence(seq).cameras[0], reference)
    write_camera(seq / "camera.yaml", reference)
    with pytest.raises(InputError, match="holds camera.yaml and camera.xml; keep one"):
        hjm.load_sequence(seq)
