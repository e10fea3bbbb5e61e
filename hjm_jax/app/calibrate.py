"""`hjm calibrate`: cameras from videos (or image folders) of a checkerboard.

1. Corners found in each input's frames (OpenCV's detector, refined to sub-pixel).
2. Each camera's intrinsics and distortion (`cv2.calibrateCamera` on up to `--max-frames`
   board views spread over the input).
3. With several cameras, taken at the same moments: the world is the board where the first
   camera first sees it; every other camera is placed through frames where the board's pose
   is known, and the board poses of the frames it adds follow. OpenCV may number a board's
   corners from any of its four corners, differently in two views of the same moment, so the
   numbering of each view is chosen to agree with the poses known.
4. A bundle adjustment (`scipy.optimize.least_squares`, robust soft-L1 loss) refines every
   camera's intrinsics, distortion and pose and every board pose at once, over all views.

SciPy comes with JAX (a dependency of it); its sparse trust-region least squares is the
well-kept tool for this job. The report gives each camera's RMS reprojection error in
pixels and the frames it used.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from hjm_jax.data.calibration import Board, Camera, project_points, rodrigues
from hjm_jax.data.camera_files import write_camera, write_group
from hjm_jax.data.files import atomic_output, check_output_folder
from hjm_jax.data.opencv import cv2
from hjm_jax.errors import InputError

MAX_SCANNED = 300  # frames of each input searched for the board (spread over it)


def parse_board(text: str | None) -> Board:
    """`checkerboard:COLSxROWS:SQUARE_MM` (inner corners)."""
    if not text:
        raise InputError("--board: required, as checkerboard:COLSxROWS:SQUARE_MM (inner corners)")
    parts = text.split(":")
    try:
        kind, grid, square = parts
        cols, rows = (int(v) for v in grid.lower().split("x"))
        side = float(square)
    except ValueError:
        raise InputError(
            f"--board: must be checkerboard:COLSxROWS:SQUARE_MM (e.g. checkerboard:9x6:25), "
            f"got {text!r}"
        ) from None
    if kind != "checkerboard":
        raise InputError(f"--board: only checkerboard boards are supported, got {kind!r}")
    if cols < 3 or rows < 3 or not 0 < side < 10_000:
        raise InputError(
            f"--board: need at least 3x3 inner corners and a positive square, got {text!r}"
        )
    if cols == rows:
        raise InputError(
            "--board: a square grid of corners has no orientation; use a board with COLS != ROWS"
        )
    return Board(cols, rows, side)


def frame_source(path: Path):
    """A video or a folder of images."""
    from hjm_jax.data.sequence import FolderFrames, VideoFrames

    if path.is_dir():
        return FolderFrames(path)
    if path.is_file():
        return VideoFrames(path)
    raise InputError(f"{path}: no such video or folder")


def detect(gray: np.ndarray, board: Board) -> np.ndarray | None:
    """(rows * cols, 2) sub-pixel inner corners in OpenCV's numbering, or None."""
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    ok, corners = cv2.findChessboardCorners(gray, (board.cols, board.rows), flags=flags)
    if not ok:
        return None
    c = corners.reshape(-1, 2)
    spacing = np.median(
        np.linalg.norm(np.diff(c.reshape(board.rows, board.cols, 2), axis=1), axis=-1)
    )
    half = int(np.clip(spacing / 4, 2, 11))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    refined = cv2.cornerSubPix(gray, corners, (half, half), (-1, -1), criteria)
    return refined.reshape(-1, 2).astype(np.float64)


def find_corners(source, board: Board, frames: int) -> dict[int, np.ndarray]:
    """{frame: corners} over up to MAX_SCANNED frames of the first `frames`, spread evenly."""
    stride = max(1, int(np.ceil(frames / MAX_SCANNED)))
    found = {}
    for t, img in enumerate(source.iter_raw()):
        if t >= frames:
            break
        if t % stride:
            continue
        corners = detect(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), board)
        if corners is not None:
            found[t] = corners
    return found


def spread(frames: list[int], count: int) -> list[int]:
    """Up to `count` of `frames` (sorted), evenly spaced, the first always among them."""
    if len(frames) <= count:
        return list(frames)
    picks = np.unique(np.round(np.linspace(0, len(frames) - 1, count)).astype(int))
    return [frames[i] for i in picks]


class Intrinsics(NamedTuple):
    K: np.ndarray
    dist: np.ndarray
    rms: float


def calibrate_intrinsics(
    corners: dict[int, np.ndarray],
    frames: list[int],
    board: Board,
    size: tuple[int, int],
    k3: bool = False,
) -> Intrinsics:
    """OpenCV's calibration: K (zero skew) and k1, k2, p1, p2 (and k3 when `k3`: for wide
    lenses; with an ordinary lens and boards that do not reach the image's corners it
    overfits, 0.9-1.3 where the truth was 0 on rendered boards, 9-14 px off at the edges)."""
    obj = [board.corners().astype(np.float32)] * len(frames)
    img = [corners[f].astype(np.float32) for f in frames]
    flags = 0 if k3 else cv2.CALIB_FIX_K3
    rms, K, dist, _, _ = cv2.calibrateCamera(obj, img, size, None, None, flags=flags)
    return Intrinsics(K.astype(np.float64), dist.reshape(-1)[:5].astype(np.float64), float(rms))


# --- poses: (R, t) pairs; a board pose maps board -> world, a camera pose world -> camera.


def compose(a, b):
    """a ∘ b for (R, t) pairs: x -> Ra (Rb x + tb) + ta."""
    return a[0] @ b[0], a[0] @ b[1] + a[1]


def invert(a):
    return a[0].T, -a[0].T @ a[1]


def solve_pnp(corners: np.ndarray, board: Board, intr: Intrinsics):
    """Board -> camera pose from one view's corners."""
    ok, rvec, tvec = cv2.solvePnP(board.corners(), corners, intr.K, intr.dist)
    if not ok:  # pragma: no cover - solvePnP on a detected board does not fail
        raise InputError("calibrate: could not find the board's pose in a view")
    return cv2.Rodrigues(rvec)[0], tvec.reshape(3)


def renumberings(board: Board) -> list[np.ndarray]:
    """The four ways OpenCV may number a board's corners, as index arrays into its corners."""
    idx = np.arange(board.rows * board.cols).reshape(board.rows, board.cols)
    return [idx.ravel(), idx[::-1].ravel(), idx[:, ::-1].ravel(), idx[::-1, ::-1].ravel()]


def reprojection(camera: Camera, board_pose, corners: np.ndarray, board: Board) -> np.ndarray:
    """Per-corner pixel error of a board at `board_pose` (world) seen by `camera`."""
    world = board.corners() @ board_pose[0].T + board_pose[1]
    uv, _ = project_points(camera, world)
    return np.linalg.norm(uv - corners, axis=-1)


def initial_poses(
    corners: list[dict[int, np.ndarray]], intr: list[Intrinsics], board: Board, sizes
) -> tuple[list, dict[int, Any], list[dict[int, np.ndarray]]]:
    """Camera poses, board poses per frame, and each view's corners renumbered to agree.

    The world is the board where camera 0 first sees it. A camera is placed from the
    frames where it sees a board whose pose is already known: every numbering of every such
    view gives a candidate pose; the candidate with the least median reprojection error over
    them all wins, and each view then takes the numbering that fits it best.
    """
    views = len(corners)
    first = min(corners[0])
    cams: list = [None] * views
    cams[0] = solve_pnp(corners[0][first], board, intr[0])
    boards: dict[int, Any] = {}
    aligned = [dict(c) for c in corners]

    def add_boards(i):
        for f, c in aligned[i].items():
            if f not in boards:
                boards[f] = compose(invert(cams[i]), solve_pnp(c, board, intr[i]))

    boards[first] = (np.eye(3), np.zeros(3))
    add_boards(0)
    placed = {0}
    while len(placed) < views:
        progress = False
        for i in range(views):
            if i in placed:
                continue
            shared = [f for f in corners[i] if f in boards]
            if not shared:
                continue
            cams[i] = _place(corners[i], aligned[i], shared, boards, intr[i], sizes[i], board)
            add_boards(i)
            placed.add(i)
            progress = True
        if not progress:
            lost = next(i for i in range(views) if i not in placed)
            raise InputError(
                f"INPUT {lost + 1}: never sees the board at the same moment as the cameras "
                "already placed; film the board where both see it"
            )
    return cams, boards, aligned


def _place(corners, aligned, shared, boards, intr, size, board):
    """Camera pose from the views `shared` of boards whose poses are known (renumbering
    `aligned`'s views of them to agree): the candidate (a view, a numbering) whose pose has
    the least median reprojection error over all of them."""
    orders = renumberings(board)

    def error(pose, f, how=np.median):
        cam = Camera(intr.K, intr.dist, pose[0], pose[1], *size)
        return [how(reprojection(cam, boards[f], corners[f][o], board)) for o in orders]

    best, best_err = None, np.inf
    for f in shared[:: max(1, len(shared) // 10)]:
        for o in orders:
            pose = compose(solve_pnp(corners[f][o], board, intr), invert(boards[f]))
            err = float(np.median([min(error(pose, g)) for g in shared]))
            if err < best_err:
                best, best_err = pose, err
    for f in shared:
        aligned[f] = corners[f][orders[int(np.argmin(error(best, f, np.mean)))]]
    return best


def bundle_adjust(cams, boards, aligned, intr, board: Board, sizes, first: int, k3=False):
    """Refine intrinsics (fx, fy, cx, cy, k1, k2, p1, p2, and k3 when `k3`), camera poses
    and board poses (the first frame's board stays the world) by sparse robust least
    squares."""
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix

    views = len(cams)
    frames = sorted({f for a in aligned for f in a if f != first})
    fidx = {f: k for k, f in enumerate(frames)}
    obs = [(i, f) for i in range(views) for f in sorted(aligned[i])]
    pts = board.corners()
    n = len(pts)

    def pack(intr_, cams_, boards_):
        out = []
        for it in intr_:
            out += [it.K[0, 0], it.K[1, 1], it.K[0, 2], it.K[1, 2], *it.dist]
        for c in cams_:
            out += [*cv2.Rodrigues(c[0])[0].ravel(), *c[1]]
        for f in frames:
            out += [*cv2.Rodrigues(boards_[f][0])[0].ravel(), *boards_[f][1]]
        return np.asarray(out, np.float64)

    ni, nc = 9 * views, 6 * views

    def unpack(x):
        it = x[:ni].reshape(views, 9)
        cp = x[ni : ni + nc].reshape(views, 6)
        bp = x[ni + nc :].reshape(len(frames), 6)
        return it, (rodrigues(cp[:, :3]), cp[:, 3:]), (rodrigues(bp[:, :3]), bp[:, 3:])

    targets = np.concatenate([aligned[i][f] for i, f in obs])

    def camera(i, it, cr, ct):
        """Camera i of the parameters: K (zero skew) from fx, fy, cx, cy; its distortion."""
        fx, fy, cx, cy = it[i, :4]
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        return Camera(K, it[i, 4:].copy(), cr[i], ct[i], *sizes[i])

    def residuals(x):
        it, (cr, ct), (br, bt) = unpack(x)
        out = []
        for i in range(views):
            mine = [f for (j, f) in obs if j == i]
            R = np.stack([np.eye(3) if f == first else br[fidx[f]] for f in mine])
            t = np.stack([np.zeros(3) if f == first else bt[fidx[f]] for f in mine])
            world = np.einsum("mab,nb->mna", R, pts) + t[:, None]
            uv, _ = project_points(camera(i, it, cr, ct), world)
            out.append(uv.reshape(-1, 2))
        return (np.concatenate(out) - targets).ravel()

    sparsity = lil_matrix((len(obs) * n * 2, ni + nc + 6 * len(frames)), dtype=int)
    for k, (i, f) in enumerate(obs):
        rows = slice(k * n * 2, (k + 1) * n * 2)
        sparsity[rows, 9 * i : 9 * i + 9] = 1
        sparsity[rows, ni + 6 * i : ni + 6 * i + 6] = 1
        if f != first:
            c0 = ni + nc + 6 * fidx[f]
            sparsity[rows, c0 : c0 + 6] = 1
    x0 = pack(intr, cams, boards)
    free = np.ones(x0.size, bool)
    if not k3:
        free[8:ni:9] = False  # k3 stays 0

    def free_residuals(z):
        x = x0.copy()
        x[free] = z
        return residuals(x)

    fit = least_squares(
        free_residuals,
        x0[free],
        jac_sparsity=sparsity.tocsc()[:, np.flatnonzero(free)],
        method="trf",
        x_scale="jac",
        loss="soft_l1",
        f_scale=1.0,
        max_nfev=100,
    )
    x = x0.copy()
    x[free] = fit.x
    it, (cr, ct), _ = unpack(x)
    r = fit.fun.reshape(-1, 2)
    cameras, rms = [], []
    order = np.array([i for i, _ in obs for _ in range(n)])
    for i in range(views):
        cameras.append(camera(i, it, cr, ct))
        rms.append(float(np.sqrt(np.mean(np.sum(r[order == i] ** 2, axis=1)))))
    return cameras, rms


def calibrate(
    sources: list,
    board: Board,
    max_frames: int = 40,
    names: list[str] | None = None,
    k3: bool = False,
) -> tuple[list[Camera], list[dict]]:
    """Cameras (SPEC's convention) and a report entry per camera from board videos."""
    names = names or [f"INPUT {i + 1}" for i in range(len(sources))]
    frames = min(s.num_frames for s in sources)
    sizes = [(s.shape[1], s.shape[0]) for s in sources]
    corners = []
    for s, name in zip(sources, names, strict=True):
        found = find_corners(s, board, frames)
        if len(found) < 4:
            raise InputError(
                f"{name}: the {board.cols}x{board.rows} board was found in {len(found)} frames; "
                "need at least 4 (check --board: inner corners, COLSxROWS)"
            )
        corners.append(found)
    intr, used = [], []
    for c, size in zip(corners, sizes, strict=True):
        chosen = spread(sorted(c), max_frames)
        intr.append(calibrate_intrinsics(c, chosen, board, size, k3))
        used.append(chosen)
    if len(sources) == 1:
        first = min(corners[0])
        R, t = solve_pnp(corners[0][first], board, intr[0])
        cam = Camera(intr[0].K, intr[0].dist, R, t, *sizes[0])
        return [cam], [{"reprojection_px": intr[0].rms, "frames_used": len(used[0])}]
    cams, boards, aligned = initial_poses(corners, intr, board, sizes)
    first = min(corners[0])
    # Each view keeps its intrinsics' frames and every frame another camera sees too.
    seen = [set(c) for c in corners]
    shared = sorted(f for f in boards if sum(f in s for s in seen) >= 2)
    keep = set(spread(shared, max_frames)) | {first}
    kept = [
        {f: a[f] for f in a if f in keep or f in set(u)} for a, u in zip(aligned, used, strict=True)
    ]
    cameras, rms = bundle_adjust(cams, boards, kept, intr, board, sizes, first, k3)
    report = [{"reprojection_px": e, "frames_used": len(k)} for e, k in zip(rms, kept, strict=True)]
    return cameras, report


def run(args: Any) -> int:
    board = parse_board(args.board)
    if not args.inputs:
        raise InputError("calibrate: give one INPUT (a video or a folder of images) per camera")
    if not args.out:
        raise InputError("--out: the folder to write the cameras into is required")
    out = Path(args.out)
    check_output_folder(out)
    sources = [frame_source(Path(p)) for p in args.inputs]
    names = [str(p) for p in args.inputs]
    cameras, report = calibrate(sources, board, args.max_frames, names, args.k3)
    out.mkdir(parents=True, exist_ok=True)
    several = len(cameras) > 1
    names = [f"cam{i}" for i in range(len(cameras))]
    for name, cam in zip(names, cameras, strict=True):
        folder = out / name if several else out
        folder.mkdir(exist_ok=True)
        write_camera(folder / "camera.json", cam)
        if args.format == "opencv":
            (out / "opencv").mkdir(exist_ok=True)
            write_camera(out / "opencv" / f"{name}.yaml", cam)
    if args.format == "anipose":
        (out / "anipose").mkdir(exist_ok=True)
        write_group(out / "anipose" / "calibration.toml", cameras, names)
    with atomic_output(out / "calibration-report.json") as f:
        json.dump({"cameras": report}, f, indent=1)
        f.write("\n")
    for name, path, r in zip(names, args.inputs, report, strict=True):
        print(f"{name} ({path}): {r['reprojection_px']:.3f} px RMS over {r['frames_used']} frames")
    print(f"wrote {len(cameras)} camera(s) and calibration-report.json into {out}")
    return 0
