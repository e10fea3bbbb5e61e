"""The `hjm` command line. Validates everything before JAX is imported; bad input gets one
stderr line and exit status 2."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import warnings
from collections.abc import Sequence as Seq
from pathlib import Path

from hjm_jax.data.files import output_file
from hjm_jax.errors import InputError
from hjm_jax.joints import ARMS

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


class _Parser(argparse.ArgumentParser):
    """argparse that raises InputError (one line, no usage text) instead of exiting."""

    def error(self, message: str):
        raise InputError(message)


def _whole(flag: str, low: int = 1):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be at least {low}, got {value}")
        return value

    return parse


def _range_mm(text: str) -> tuple[float, float]:
    parts = text.split(":")
    try:
        lo, hi = (float(parts[0]), float(parts[-1])) if len(parts) <= 2 else (0.0, -1.0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be MM or MM:MM, got {text!r}") from None
    if not 500.0 <= lo <= hi <= 100_000.0:
        raise argparse.ArgumentTypeError(f"must be MM or LO:HI within 500-100000, got {text!r}")
    return lo, hi


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not value > 0 or value != value or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def _add_arm(p: argparse.ArgumentParser, files: str = "init.json and the CSVs then hold") -> None:
    p.add_argument(
        "--arm",
        choices=ARMS,
        default="right",
        help=f"the arm's side, or both arms ({files} six joints)",
    )


def _add_tracking_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--particles", type=_whole("--particles"), default=200, help="N, particles per joint"
    )
    p.add_argument(
        "--method",
        choices=("hjm", "naive"),
        default="hjm",
        help="the HJM filter, or the naive filter over the joint state (N^K particles)",
    )
    p.add_argument(
        "--root",
        choices=("tracked", "fixed"),
        default="tracked",
        help="track the shoulder, or keep it at its initial position",
    )
    _add_arm(p)
    p.add_argument("--seed", type=_whole("--seed", 0), default=0, help="random seed")
    p.add_argument(
        "--config",
        metavar="SETTINGS.toml",
        help="filter settings: one table per component of hjm.Settings (docs/settings.md)",
    )
    p.add_argument(
        "--skeleton",
        choices=("body25", "coco", "mediapipe"),
        help="the keypoint order of keypoints/ JSON files (default: from the keypoint count)",
    )
    p.add_argument(
        "--no-keypoints",
        action="store_true",
        help="ignore keypoint files beside the views: track from the images alone",
    )
    p.add_argument(
        "--smooth",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="after the forward pass, a backward pass over its particles: each frame's "
        "estimate uses the frames after it too (the HJM filter only; default: where the "
        "sequence has keypoints)",
    )


class _Help(argparse.HelpFormatter):
    """Help that shows each option's default (where it has one worth showing)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (
            "%(default)" not in text
            and default not in (None, False, argparse.SUPPRESS)
            and action.option_strings
        ):
            text += " (default: %(default)s)"
        return text


def build_parser() -> argparse.ArgumentParser:
    from hjm_jax import __version__

    parser = _Parser(
        prog="hjm",
        description="3D arm tracking with the Hierarchy Joint Model filter",
        formatter_class=_Help,
    )
    parser.add_argument("--version", action="version", version=f"hjm_jax {__version__}")
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)

    def command(name: str, text: str) -> argparse.ArgumentParser:
        return sub.add_parser(name, help=text, description=text, formatter_class=_Help)

    p = command("track", "track a sequence folder")
    p.add_argument("seq", metavar="SEQ", help="the sequence folder (holding init.json)")
    p.add_argument("--out", metavar="TRACK.csv", help="the track to write (required)")
    _add_tracking_options(p)
    p.add_argument("--overlay", metavar="OUT.mp4", help="a video of the track over view 0")
    p.add_argument("--info", metavar="INFO.json", help="per-frame diagnostics to write")
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="print the resolved settings, the views, frames, size and estimated memory; "
        "track nothing",
    )

    p = command("eval", "compare a track with ground truth")
    p.add_argument("track", metavar="TRACK.csv", help="the track")
    p.add_argument("truth", metavar="TRUTH.csv", help="the ground truth")
    p.add_argument(
        "--camera",
        metavar="CAMERA",
        help="a camera file: also the errors in its frame and in pixels",
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    _add_arm(p)

    p = command("synth", "render a motion into a sequence folder with ground truth")
    p.add_argument("motion", nargs="?", metavar="MOTION", help="a built-in name or a motion file")
    p.add_argument("--out", metavar="SEQ", help="the sequence folder to write (required)")
    p.add_argument("--views", type=_whole("--views"), default=1, help="cameras")
    p.add_argument("--seed", type=_whole("--seed", 0), default=0, help="random seed")
    p.add_argument("--fps", type=_positive, default=60.0, help="frame rate of the motion")
    p.add_argument(
        "--frames", type=_whole("--frames", 2), default=300, help="frames of a built-in motion"
    )
    p.add_argument(
        "--background",
        metavar="IMAGE",
        help="an image file; 'photo' (a built-in photograph per view) or 'photo:NAME' "
        "(see --list) (default: procedural clutter)",
    )
    _add_arm(p)
    p.add_argument(
        "--distance",
        type=_range_mm,
        metavar="MM[:MM]",
        help="cameras this far (or in this range) from the subject with an ordinary lens: a "
        "small subject as in real recordings (default: the motion fills the frame)",
    )
    p.add_argument(
        "--clothing",
        choices=("striped", "plain"),
        help="striped high-contrast sleeves, or one plain shirt colour (default: striped)",
    )
    p.add_argument(
        "--occluders",
        type=_whole("--occluders", 0),
        help="poles and bars between the first camera and the subject (default: 0)",
    )
    p.add_argument(
        "--realistic",
        action="store_true",
        help="the conditions of real recordings: --distance 3000:5000 --clothing plain "
        "--background photo --occluders 1 (each overridable)",
    )
    p.add_argument(
        "--keypoints",
        choices=("csv", "openpose"),
        help="also write detector-like keypoints beside each view (a simulated detector's "
        "errors, docs/keypoints.md): keypoints.csv, or keypoints/ of OpenPose JSON",
    )
    p.add_argument("--list", action="store_true", help="list the built-in motions and photos")

    p = command("batch", "track every sequence folder under ROOT")
    p.add_argument("root_dir", metavar="ROOT", help="a folder of sequence folders, or one")
    p.add_argument("--out", metavar="DIR", required=True, help="the folder to write tracks into")
    _add_tracking_options(p)
    p.add_argument(
        "--batch-size", type=_whole("--batch-size"), default=8, help="sequences tracked at once"
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep the complete tracks already in DIR and track only the rest",
    )
    g = p.add_argument_group("several processes (jax.distributed; see docs/batch.md)")
    g.add_argument("--coordinator", metavar="HOST:PORT", help="process 0's address")
    g.add_argument("--num-processes", type=_whole("--num-processes"), help="processes in all")
    g.add_argument("--process-id", type=_whole("--process-id", 0), help="this process's rank")
    g.add_argument(
        "--distributed",
        action="store_true",
        help="find the processes from the cluster (SLURM, MPI)",
    )

    p = command("calibrate", "calibrate cameras from videos of a checkerboard")
    p.add_argument(
        "inputs",
        nargs="*",
        metavar="INPUT",
        help="one per camera: a video or a folder of images, taken at the same moments",
    )
    p.add_argument(
        "--board",
        metavar="checkerboard:COLSxROWS:SQUARE_MM",
        help="the board: inner corners across and down, and the square's side in mm (required)",
    )
    p.add_argument("--out", metavar="DIR", help="the folder to write cameras into (required)")
    p.add_argument(
        "--max-frames",
        type=_whole("--max-frames", 4),
        metavar="N",
        default=40,
        help="board views used per camera for its intrinsics (spread over the input)",
    )
    p.add_argument(
        "--k3",
        action="store_true",
        help="also estimate the distortion's k3 (wide lenses; boards must reach the corners)",
    )
    p.add_argument(
        "--format",
        choices=("json", "opencv", "anipose"),
        default="json",
        help="also write OpenCV FileStorage files (DIR/opencv/cam0.yaml, ...) or aniposelib's "
        "DIR/anipose/calibration.toml; camera.json is always written",
    )

    p = command(
        "init", "write init.json from the joints' pixel positions (or keypoints) in frame 0"
    )
    p.add_argument("seq", metavar="SEQ", help="the sequence folder (its cameras are read)")
    p.add_argument(
        "--pixels",
        metavar="CLICKS.json",
        help='{"cam0": {"right_shoulder": [u, v], ...}, ...} (required)',
    )
    p.add_argument(
        "--bones",
        metavar="UPPER_MM,FORE_MM",
        help="bone lengths for joints seen in one view (default: from --height)",
    )
    p.add_argument(
        "--height",
        type=_positive,
        default=1700.0,
        metavar="MM",
        help="the subject's body height, for bone lengths by Winter's ratios (upper arm "
        "0.186, forearm 0.146 of it) when --bones is not given",
    )
    p.add_argument(
        "--shoulder-distance",
        type=_positive,
        metavar="MM",
        help="the shoulder's distance from the camera, when only one view sees it",
    )
    p.add_argument(
        "--elbow", choices=("near", "far"), default="near", help="the elbow's depth branch"
    )
    p.add_argument(
        "--wrist", choices=("near", "far"), default="near", help="the wrist's depth branch"
    )
    p.add_argument(
        "--from-keypoints",
        action="store_true",
        help="the pixel positions from the keypoints of frame 0 instead of --pixels; with "
        "two or more views and no --bones, bones from the triangulated keypoints",
    )
    p.add_argument(
        "--skeleton",
        choices=("body25", "coco", "mediapipe"),
        help="the keypoint order of keypoints/ JSON files (default: from the keypoint count)",
    )
    _add_arm(p, "init.json then holds")
    p.add_argument("--out", metavar="INIT.json", help="where to write (default: SEQ/init.json)")
    p.add_argument("--force", action="store_true", help="replace an existing file")

    p = command("demo", "render, track and evaluate the embedded default")
    p.add_argument("--out", default="hjm-demo", metavar="DIR", help="the folder to write into")
    return parser


def sequence_inputs(folder: Path) -> list[Path]:
    """Every file of a sequence folder (inputs an output must not replace)."""
    return [p for p in Path(folder).rglob("*") if p.is_file()] if Path(folder).is_dir() else []


def _distinct(outputs: dict[str, Path | None]) -> None:
    seen: dict[Path, str] = {}
    for flag, path in outputs.items():
        if path is None:
            continue
        r = path.resolve()
        if r in seen:
            raise InputError(f"{flag} {path}: same file as {seen[r]}")
        seen[r] = flag


class _Progress:
    """A tqdm bar (frames/s) on a terminal, silent otherwise; remembers how far it got."""

    def __init__(self, total: int, enabled: bool):
        self.done = 0
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="frame", file=sys.stderr, leave=False)

    def __call__(self, n: int) -> None:
        self.done += n
        if self.bar is not None:
            self.bar.update(n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _settings(args):
    """The --config file's settings, or None (the defaults)."""
    if not args.config:
        return None
    from hjm_jax.settings_file import load_settings

    return load_settings(args.config)


def cmd_track(args) -> int:
    from hjm_jax.data.sequence import load_sequence
    from hjm_jax.tracking.options import check_options, check_smooth, resolve

    seq_dir = Path(args.seq)
    inputs = sequence_inputs(seq_dir)
    if not args.out and not args.dry_run:
        raise InputError("--out: the track to write is required")
    out = output_file(args.out, "--out", inputs) if args.out else None
    overlay = output_file(args.overlay, "--overlay", inputs) if args.overlay else None
    info = output_file(args.info, "--info", inputs) if args.info else None
    _distinct({"--out": out, "--overlay": overlay, "--info": info})
    check_options(args.particles, args.method, args.root, args.seed)  # before reading frames
    check_smooth(args.smooth, args.method)
    settings = _settings(args)
    seq = load_sequence(
        seq_dir, arm=args.arm, skeleton=args.skeleton, keypoints=not args.no_keypoints
    )
    options = resolve(
        args.particles,
        args.method,
        args.root,
        args.seed,
        settings,
        views=seq.num_views,
        smooth=args.smooth,
    )
    if args.dry_run:
        from hjm_jax.app.dry_run import describe

        print(describe(seq, options))
        return 0

    from hjm_jax.data.evaluation import evaluate, format_table
    from hjm_jax.tracking.api import track_with

    progress = _Progress(seq.num_frames, sys.stderr.isatty())
    try:
        result = track_with(seq, options, progress)
    except KeyboardInterrupt:
        progress.close()
        print(
            f"hjm track: interrupted at frame {progress.done} of {seq.num_frames}; nothing written",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    progress.close()
    result.save(out)
    if info is not None:
        result.save_info(info)
    if overlay is not None:
        from hjm_jax.app.overlay import write_overlay

        write_overlay(overlay, seq, result)
    ms = 1000.0 * result.timing["filter_s"] / max(seq.num_frames - 1, 1)
    smoothed = ""
    if "smooth_s" in result.timing:
        per_frame = 1000.0 * result.timing["smooth_s"] / max(seq.num_frames - 1, 1)
        smoothed = f", backward pass {per_frame:.2f} ms/frame incl. compile"
    print(
        f"tracked {seq.num_frames} frames ({args.method}, root {args.root}, N={args.particles}): "
        f"{ms:.2f} ms/frame incl. compile{smoothed}; wrote {out}"
    )
    if seq.truth is not None:
        print(format_table(evaluate(result, seq.truth, seq.cameras[0]), seq.arm))
    return 0


def cmd_eval(args) -> int:
    from hjm_jax.data.camera_files import load_camera
    from hjm_jax.data.evaluation import evaluate, format_table
    from hjm_jax.data.files import read_joint_csv

    track = read_joint_csv(args.track, args.arm)
    truth = read_joint_csv(args.truth, args.arm)
    if track.shape[0] != truth.shape[0]:
        raise InputError(
            f"{args.track}: has {track.shape[0]} frames but {args.truth} has {truth.shape[0]}"
        )
    camera = load_camera(args.camera) if args.camera else None
    result = evaluate(track, truth, camera, arm=args.arm)
    if args.json:
        print(json.dumps(result))
    else:
        print(format_table(result, args.arm))
    return 0


def cmd_synth(args) -> int:
    from hjm_jax.scenes.motions import BUILT_IN, built_in, read_motion

    if args.list:
        from hjm_jax.scenes.synth import photo_names

        for name, (_, what) in BUILT_IN.items():
            print(f"{name:<10}{what}")
        print("photos (--background photo:NAME): " + ", ".join(photo_names()))
        return 0
    if not args.motion:
        raise InputError("synth: give a MOTION (a built-in name, see --list, or a motion file)")
    if not args.out:
        raise InputError("--out: the sequence folder to write is required")
    from hjm_jax.scenes.synth import load_background, prepare_output_folder, synthesise

    out = Path(args.out)
    prepare_output_folder(out)
    real = args.realistic
    if real:
        args.distance = args.distance or (3000.0, 5000.0)
        args.background = args.background or "photo"
    clothing = args.clothing or ("plain" if real else "striped")
    occluders = (1 if real else 0) if args.occluders is None else args.occluders
    background = args.background
    if background and background != "photo":
        background = load_background(background)
    if args.motion in BUILT_IN:
        points = built_in(args.motion, args.frames, args.fps, args.seed)
    else:
        points = read_motion(args.motion, args.arm)
    synthesise(
        points,
        out,
        views=args.views,
        seed=args.seed,
        fps=args.fps,
        background=background,
        arm=args.arm,
        distance=args.distance,
        clothing=clothing,
        occluders=occluders,
        keypoints=args.keypoints,
    )
    frames = next(iter(points.values())).shape[0]
    print(f"wrote {out}: {frames} frames, {args.views} view(s), {args.fps:g} fps")
    return 0


def cmd_batch(args) -> int:
    from hjm_jax.app.batch import run_batch
    from hjm_jax.app.distributed import process_group

    settings = _settings(args)
    group = process_group(args.coordinator, args.num_processes, args.process_id, args.distributed)
    return run_batch(
        Path(args.root_dir),
        Path(args.out),
        particles=args.particles,
        method=args.method,
        root=args.root,
        arm=args.arm,
        seed=args.seed,
        settings=settings,
        batch_size=args.batch_size,
        resume=args.resume,
        progress=sys.stderr.isatty(),
        group=group,
        skeleton=args.skeleton,
        keypoints=not args.no_keypoints,
        smooth=args.smooth,
    )


def cmd_calibrate(args) -> int:
    from hjm_jax.app.calibrate import run

    return run(args)


def cmd_init(args) -> int:
    from hjm_jax.app.init_pose import run

    return run(args)


def cmd_demo(args) -> int:
    from hjm_jax.app.demo import run

    run(args.out)
    return 0


COMMANDS = {
    "track": cmd_track,
    "eval": cmd_eval,
    "synth": cmd_synth,
    "batch": cmd_batch,
    "calibrate": cmd_calibrate,
    "init": cmd_init,
    "demo": cmd_demo,
}


def _use_compilation_cache() -> None:
    """Keep compiled programs between runs (JAX's persistent cache) in the user's cache
    folder, unless JAX_COMPILATION_CACHE_DIR says otherwise: the first `hjm track` compiles
    for several seconds, later ones with the same shapes load it instead. Must run before
    JAX is imported; an unwritable cache folder just means no cache."""
    if "JAX_COMPILATION_CACHE_DIR" in os.environ:
        return
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    folder = base / "hjm_jax" / "jax"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return
    if os.access(folder, os.W_OK):
        os.environ["JAX_COMPILATION_CACHE_DIR"] = str(folder)


_show_other_warning = warnings.showwarning


def _show_warning(message, category, filename, lineno, file=None, line=None):
    """Our own warnings as one line on stderr ("hjm: warning: ..."), others as Python shows
    them."""
    from hjm_jax.errors import HJMWarning

    if issubclass(category, HJMWarning):
        print(f"hjm: warning: {message}", file=sys.stderr)
    else:
        _show_other_warning(message, category, filename, lineno, file, line)


def main(argv: Seq[str] | None = None) -> int:
    """Run `hjm`; returns the exit status (0 ok, 2 bad input, 130 interrupted)."""
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    if "jax" not in sys.modules:
        _use_compilation_cache()
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            raise InputError("a command is needed: " + ", ".join(COMMANDS) + " (see hjm --help)")
        with warnings.catch_warnings():
            # Other libraries' deprecation notices are for developers, not the user's
            # terminal (SPEC: one line on bad input); warnings of our own would still show.
            for category in (DeprecationWarning, PendingDeprecationWarning, FutureWarning):
                warnings.filterwarnings("ignore", category=category)
            warnings.showwarning = _show_warning
            return COMMANDS[args.command](args)
    except InputError as e:
        print(f"hjm: {str(e).splitlines()[0] if str(e) else 'bad input'}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("hjm: interrupted; nothing written", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # output piped into `head` and the like: stop quietly
        with contextlib.suppress(OSError):
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - no flush error at exit
        return 0


if __name__ == "__main__":
    sys.exit(main())
