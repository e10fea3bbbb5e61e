"""Files: camera.json variants, init.json, CSVs, sequence folders; bad input is one clear line."""

import json

import cv2
import numpy as np
import pytest
from helpers import SPEC_CAMERA

import hjm_jax as hjm
from hjm_jax.data.files import natural_key, read_joint_csv, write_joint_csv
from hjm_jax.joints import joint_names


def _write(path, data):
    path.write_text(json.dumps(data) if not isinstance(data, str) else data)
    return path


def test_camera_variants_load_the_same(tmp_path):
    base = hjm.load_camera(_write(tmp_path / "a.json", SPEC_CAMERA))
    rvec, _ = cv2.Rodrigues(np.array(SPEC_CAMERA["R"]))
    variants = [
        {**{k: v for k, v in SPEC_CAMERA.items() if k != "R"}, "rvec": rvec.ravel().tolist()},
        {**SPEC_CAMERA, "t": [[0.0], [1300.0], [3500.0]]},
        {k: v for k, v in SPEC_CAMERA.items() if k != "dist"},
        {**SPEC_CAMERA, "dist": [0.0, 0.0, 0.0, 0.0]},
        {**SPEC_CAMERA, "dist": [[0.0, 0.0, 0.0, 0.0, 0.0]]},
    ]
    for i, v in enumerate(variants):
        cam = hjm.load_camera(_write(tmp_path / f"v{i}.json", v))
        for a, b in zip(cam, base, strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-9)
    assert base.size == (640, 480)


@pytest.mark.parametrize(
    "change,message",
    [
        ({"K": [[1, 0], [0, 1]]}, "K must be 3x3"),
        ({"K": [[1000, 0, 320], [0, 1000, 240], [0, 0, 1]], "t": [0, 1, "x"]}, "t must be numbers"),
        ({"t": [0, float("nan"), 1]}, "non-finite"),
        ({"R": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]}, "not a rotation"),
        ({"R": [[2, 0, 0], [0, 1, 0], [0, 0, 1]]}, "not a rotation"),
        ({"width": -5}, "width"),
        ({"height": 1.5}, "height"),
        ({"dist": [0, 0, 0]}, "dist"),
    ],
)
def test_bad_camera(tmp_path, change, message):
    data = {**SPEC_CAMERA, **change}
    text = json.dumps(data)  # a NaN is written as NaN, which Python's JSON reader accepts
    path = _write(tmp_path / "camera.json", text)
    with pytest.raises(hjm.InputError, match=message) as e:
        hjm.load_camera(path)
    assert "camera.json" in str(e.value) and "\n" not in str(e.value)


def test_camera_missing_and_not_json(tmp_path):
    with pytest.raises(hjm.InputError, match="file not found"):
        hjm.load_camera(tmp_path / "nope.json")
    with pytest.raises(hjm.InputError, match="not valid JSON"):
        hjm.load_camera(_write(tmp_path / "c.json", "{width: 3"))
    with pytest.raises(hjm.InputError, match="missing 'K'"):
        hjm.load_camera(_write(tmp_path / "d.json", {"width": 1, "height": 1, "t": [0, 0, 0]}))


def test_csv_round_trip_and_validation(tmp_path):
    rng = np.random.default_rng(0)
    joints = rng.normal(0, 500, (5, 3, 3))
    write_joint_csv(tmp_path / "t.csv", joints, "left")
    text = (tmp_path / "t.csv").read_text()
    assert text.startswith("frame,left_shoulder_x,left_shoulder_y,left_shoulder_z,left_elbow_x")
    np.testing.assert_allclose(read_joint_csv(tmp_path / "t.csv", "left"), joints, atol=5e-4)
    with pytest.raises(hjm.InputError, match="right_shoulder_x"):
        read_joint_csv(tmp_path / "t.csv", "right")
    lines = text.splitlines()
    bad = tmp_path / "bad.csv"
    bad.write_text(
        "\n".join(lines[:2] + [lines[2].replace(lines[2].split(",")[3], "abc", 1)]) + "\n"
    )
    with pytest.raises(hjm.InputError, match="line 3.*not a number"):
        read_joint_csv(bad, "left")
    bad.write_text("\n".join([lines[0], lines[1], lines[3]]) + "\n")
    with pytest.raises(hjm.InputError, match="expected frame 1"):
        read_joint_csv(bad, "left")


def test_outputs_get_ordinary_permissions(tmp_path):
    import os

    old = os.umask(0o022)
    try:
        write_joint_csv(tmp_path / "t.csv", np.zeros((2, 3, 3)))
    finally:
        os.umask(old)
    assert (tmp_path / "t.csv").stat().st_mode & 0o777 == 0o644


def test_natural_order():
    names = ["10.png", "2.png", "1.png", "frame_11.png", "frame_3.png"]
    assert sorted(names, key=natural_key) == [
        "1.png",
        "2.png",
        "10.png",
        "frame_3.png",
        "frame_11.png",
    ]


def _init_dict(pose, arm="right"):
    """init.json's dict of a (3, 3) pose, or (6, 3) with `arm="both"`."""
    return {n: list(map(float, p)) for n, p in zip(joint_names(arm), pose, strict=True)}


def make_folder(root, frames, cam, truth, *, kind="frames", views=1, arm="right"):
    """A SPEC sequence folder of in-memory frames (frames/ images or video.mp4). `frames`
    and `cam` are one view's, or lists of each view's (then `views` is their count); truth
    (T, 3, 3), or (T, 6, 3) with `arm="both"`."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "init.json").write_text(json.dumps(_init_dict(truth[0], arm)))
    write_joint_csv(root / "truth.csv", truth, arm)
    if isinstance(frames, list):
        views = len(frames)
    dirs = [root] if views == 1 and kind != "cam" else [root / f"cam{i}" for i in range(views)]
    all_frames = frames if isinstance(frames, list) else [frames] * views
    cams = cam if isinstance(cam, list) else [cam] * views
    for d, frames, cam in zip(dirs, all_frames, cams, strict=True):
        d.mkdir(exist_ok=True)
        (d / "camera.json").write_text(json.dumps(cam.to_dict()))
        if kind == "video":
            h, w = frames.shape[1:3]
            vw = cv2.VideoWriter(str(d / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30, (w, h))
            for f in frames:
                vw.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
            vw.release()
        else:
            (d / "frames").mkdir()
            for t, f in enumerate(frames):
                cv2.imwrite(str(d / "frames" / f"{t}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    return root


@pytest.fixture(scope="module")
def short(scene_sequence):
    frames, cam, truth = scene_sequence
    return frames[:10], cam, truth[:10]


def test_load_frames_folder_video_and_views(tmp_path, short):
    frames, cam, truth = short
    a = hjm.load_sequence(make_folder(tmp_path / "a", frames, cam, truth))
    assert a.num_frames == 10 and a.num_views == 1
    got = np.stack([f[0] for f in a.iter_frames()])
    np.testing.assert_array_equal(got, frames)  # PNG is lossless, RGB order kept
    np.testing.assert_allclose(a.truth, truth, atol=5e-4)
    b = hjm.load_sequence(make_folder(tmp_path / "b", frames, cam, truth, kind="video"))
    assert b.num_frames == 10
    first = next(b.iter_frames())[0].astype(float)
    assert np.abs(first - frames[0]).mean() < 12  # lossy codec, same picture, RGB order
    # two views, each its own camera and frames, read back each as its own
    other = cam._replace(K=np.asarray(cam.K, float) * [[1.1], [1.1], [1.0]])
    views = [frames, frames[:, ::-1].copy()]
    c = hjm.load_sequence(make_folder(tmp_path / "c", views, [cam, other], truth, kind="cam"))
    assert c.num_views == 2
    got = [np.stack([f[v] for f in c.iter_frames()]) for v in range(2)]
    for v in range(2):
        np.testing.assert_array_equal(got[v], views[v])
    np.testing.assert_allclose(c.cameras[1].K, other.K)
    assert not np.allclose(c.cameras[0].K, c.cameras[1].K)


def test_bad_sequence_folders(tmp_path, short):
    frames, cam, truth = short
    good = make_folder(tmp_path / "g", frames, cam, truth)
    (good / "video.mp4").write_bytes(b"not a video")
    with pytest.raises(hjm.InputError, match="both video.mp4 and frames"):
        hjm.load_sequence(good)
    v = make_folder(tmp_path / "v", frames, cam, truth, kind="video")
    (v / "video.mp4").write_bytes(b"garbage" * 10)
    with pytest.raises(hjm.InputError, match="video.mp4: cannot open video"):
        hjm.load_sequence(v)
    m = make_folder(tmp_path / "m", frames, cam, truth, kind="cam", views=2)
    (m / "frames").mkdir()
    with pytest.raises(hjm.InputError, match="both a top-level"):
        hjm.load_sequence(m)
    d = make_folder(tmp_path / "d", frames, cam, truth, kind="cam", views=2)
    (d / "cam1" / "frames" / "9.png").unlink()
    with pytest.raises(hjm.InputError, match="views differ in length"):
        hjm.load_sequence(d)
    t = make_folder(tmp_path / "t", frames, cam, truth[:9])
    with pytest.raises(hjm.InputError, match="truth has 9 frames but the video has 10"):
        hjm.load_sequence(t)
    s = make_folder(tmp_path / "s", frames, cam, truth)
    cv2.imwrite(str(s / "frames" / "3.png"), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(hjm.InputError, match="3.png: size 10x10 differs"):
        hjm.load_sequence(s)
    n = make_folder(tmp_path / "n", frames, cam, truth)
    (n / "frames" / "notes.txt").write_text("x")
    with pytest.raises(hjm.InputError, match="notes.txt: not an image"):
        hjm.load_sequence(n)
    w = make_folder(tmp_path / "w", frames, cam, truth)
    (w / "camera.json").write_text(json.dumps({**cam.to_dict(), "width": 640}))
    with pytest.raises(hjm.InputError, match="frames are 320x240 but the camera says 640x240"):
        hjm.load_sequence(w)


def test_empty_and_truncated_videos(tmp_path, short):
    frames, cam, truth = short
    v = make_folder(tmp_path / "e", frames, cam, truth, kind="video")
    data = (v / "video.mp4").read_bytes()
    (v / "video.mp4").write_bytes(b"")
    with pytest.raises(hjm.InputError, match="video.mp4: cannot open video"):
        hjm.load_sequence(v)
    (v / "video.mp4").write_bytes(data[: len(data) // 2])
    with pytest.raises(hjm.InputError, match="video.mp4"):
        hjm.load_sequence(v)
    (v / "video.mp4").unlink()
    with pytest.raises(hjm.InputError, match="no video.mp4 or frames"):
        hjm.load_sequence(v)


def test_truth_with_a_non_finite_value(tmp_path, short):
    frames, cam, truth = short
    f = make_folder(tmp_path / "n", frames, cam, truth)
    lines = (f / "truth.csv").read_text().splitlines()
    parts = lines[3].split(",")
    parts[4] = "nan"
    lines[3] = ",".join(parts)
    (f / "truth.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(hjm.InputError, match="truth.csv: line 4 holds a non-finite value"):
        hjm.load_sequence(f)


@pytest.mark.parametrize(
    "init,message",
    [
        ({"right_shoulder": [0, 0, 0], "right_elbow": [0, 0, -290]}, "missing joint 'right_wrist'"),
        (
            {"right_shoulder": [0, 0, 0], "right_elbow": [0, 0, 0], "right_wrist": [1, 2, 3]},
            "coincide",
        ),
        (
            {"right_shoulder": [0, 0, "a"], "right_elbow": [0, 0, 1], "right_wrist": [1, 2, 3]},
            "numbers",
        ),
        ({"right_shoulder": [0, 0], "right_elbow": [0, 0, 1], "right_wrist": [1, 2, 3]}, "three"),
    ],
)
def test_bad_init(tmp_path, short, init, message):
    frames, cam, truth = short
    f = make_folder(tmp_path / "i", frames, cam, truth)
    (f / "init.json").write_text(json.dumps(init))
    with pytest.raises(hjm.InputError, match=message):
        hjm.load_sequence(f)
    with pytest.raises(hjm.InputError, match="not finite"):
        hjm.Sequence.from_arrays(frames, cam, np.full((3, 3), np.nan))


def test_left_arm_names(tmp_path, short):
    frames, cam, truth = short
    f = make_folder(tmp_path / "l", frames, cam, truth)
    with pytest.raises(hjm.InputError, match="left_shoulder"):
        hjm.load_sequence(f, arm="left")
    (f / "init.json").write_text(json.dumps(_init_dict(truth[0], "left")))
    write_joint_csv(f / "truth.csv", truth, "left")
    seq = hjm.load_sequence(f, arm="left")
    assert seq.arm == "left"
