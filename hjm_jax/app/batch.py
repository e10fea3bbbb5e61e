"""`hjm batch`: every sequence folder under a root, tracked in batches, one CSV each and a summary.

A broken sequence is reported on its own line and skipped; the others' results are kept and
the command exits 2 at the end. Outputs are written atomically, so a rerun replaces them.
"""

from __future__ import annotations

import csv
import os
import sys
from functools import partial
from pathlib import Path

import numpy as np

from hjm_jax.app import distributed
from hjm_jax.app.distributed import ProcessGroup
from hjm_jax.data.files import atomic_output, check_output_folder, natural_key, read_joint_csv
from hjm_jax.data.sequence import is_sequence_folder, load_sequence
from hjm_jax.errors import InputError
from hjm_jax.joints import joint_names


def find_sequences(root: Path) -> list[Path]:
    """Sequence folders under `root` (root itself may be one); not searched inside one."""
    if not root.is_dir():
        raise InputError(f"{root}: not a folder")
    if is_sequence_folder(root):
        return [root]
    found = []
    for dirpath, dirnames, _ in os.walk(root):
        here = Path(dirpath)
        if here != root and is_sequence_folder(here):
            found.append(here)
            dirnames[:] = []  # a sequence folder is not searched inside
            continue
        dirnames.sort(key=natural_key)
    return sorted(found, key=lambda p: [natural_key(part) for part in p.relative_to(root).parts])


def output_path(root: Path, seq_dir: Path, out: Path) -> Path:
    """DIR/<path relative to ROOT>.csv (ROOT itself: DIR/<its name>.csv)."""
    rel = Path(seq_dir.name) if seq_dir == root else seq_dir.relative_to(root)
    return out / rel.with_name(rel.name + ".csv")


def run_batch(
    folder: Path,
    out: Path,
    *,
    particles: int = 200,
    method: str = "hjm",
    root: str = "tracked",
    arm: str = "right",
    seed: int = 0,
    settings=None,
    batch_size: int = 8,
    resume: bool = False,
    progress: bool = False,
    group: ProcessGroup = distributed.ONE_PROCESS,
    skeleton: str | None = None,
    keypoints: bool = True,
    smooth: bool | None = None,
) -> int:
    """Track every sequence under `folder` into `out`; returns the exit status (0 or 2).

    With several processes (`group`), each tracks its share and writes its own tracks;
    process 0 writes the summary of all of them. With `resume`, a sequence whose track in
    `out` is already complete (one row per frame) is not tracked again; its summary row is
    read off that file, as every row is, so the summary equals an uninterrupted run's.
    Keypoints beside the views are evidence unless `keypoints` is False (`skeleton`: their
    order in OpenPose-style JSON). `smooth` as `track` takes it: the backward pass for every
    track (True), none (False), or those with keypoints (None).
    """
    from hjm_jax.tracking.options import check_options, check_smooth

    check_options(particles, method, root, seed)
    check_smooth(smooth, method)
    check_output_folder(out)
    seq_dirs = find_sequences(folder)
    if not seq_dirs:
        raise InputError(f"{folder}: no sequence folders (folders holding init.json) found")
    distributed.start(group)
    try:
        names = [str(Path(d.name) if d == folder else d.relative_to(folder)) for d in seq_dirs]
        mine = group.share(list(zip(names, seq_dirs, strict=True)))
        rows: list = []
        failed: list[tuple[str, str]] = []
        opts = dict(
            particles=particles,
            method=method,
            root=root,
            seed=seed,
            settings=settings,
            smooth=smooth,
        )
        try:
            load = partial(load_sequence, arm=arm, skeleton=skeleton, keypoints=keypoints)
            _track_share(folder, out, mine, load, batch_size, resume, progress, opts, rows, failed)
        except KeyboardInterrupt:
            print(
                f"hjm batch: interrupted; {len(rows)} of {len(mine)} tracks written "
                f"(each whole), no summary",
                file=sys.stderr,
            )
            return 130
        try:
            every = distributed.gather(group, {"rows": rows, "failed": failed})
        except distributed.ProcessLost as e:
            names = ", ".join(map(str, e.ranks))
            print(
                f"hjm batch: process {names} stopped ({e}); this process's {len(rows)} tracks "
                f"are written; run the same command with --resume to finish",
                file=sys.stderr,
            )
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(2)  # not jax.distributed.shutdown(): its barrier would wait for the lost
    finally:
        distributed.stop(group)
    order = {name: i for i, name in enumerate(names)}
    rows = sorted((r for e in every for r in e["rows"]), key=lambda r: order[r[0]])
    failed = sorted((f for e in every for f in e["failed"]), key=lambda f: order[f[0]])
    if distributed.rank(group) == 0:
        write_summary(out, rows, failed, arm)
        print(
            f"tracked {len(rows)} of {len(seq_dirs)} sequences into {out}"
            + (f"; {len(failed)} failed" if failed else "")
        )
    else:
        print(f"process {distributed.rank(group)}: tracked its share into {out}")
    return 2 if failed else 0


def complete_track(path: Path, seq, arm: str) -> np.ndarray | None:
    """The track at `path` if it is a whole track of `seq` (its header, one row per frame),
    else None."""
    if not path.is_file():
        return None
    try:
        joints = read_joint_csv(path, arm)
    except InputError:
        return None
    return joints if joints.shape[0] == seq.num_frames else None


def _summary_row(name: str, path: Path, seq, arm: str):
    """A summary row from the track as written (so a resumed run's rows equal a whole run's)."""
    from hjm_jax.data.evaluation import evaluate

    joints = read_joint_csv(path, arm)
    return (
        name,
        seq.num_frames,
        evaluate(joints, seq.truth, arm=arm) if seq.truth is not None else None,
    )


def _track_share(folder, out, share, load, batch_size, resume, progress, opts, rows, failed):
    """Load, track and write `share` ((name, folder) pairs), adding to `rows` (written,
    to summarise) and `failed` as it goes."""
    loaded = []
    for name, d in share:
        try:
            seq = load(d)
        except InputError as e:
            failed.append((name, str(e)))
            print(f"hjm: {e}", file=sys.stderr)
            continue
        path = output_path(folder, d, out)
        if resume and complete_track(path, seq, seq.arm) is not None:
            rows.append(_summary_row(name, path, seq, seq.arm))
            continue
        loaded.append((name, d, seq))
    out.mkdir(parents=True, exist_ok=True)
    from hjm_jax.tracking.api import track, track_batch

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=sum(s.num_frames for _, _, s in loaded),
            unit="frame",
            file=sys.stderr,
            leave=False,
        )
    update = bar.update if bar is not None else None
    try:
        for start in range(0, len(loaded), batch_size):
            part = loaded[start : start + batch_size]
            seqs = [s for _, _, s in part]
            try:
                tracks = track_batch(seqs, batch_size=batch_size, progress=update, **opts)
            except InputError:
                # Something broke while reading frames: isolate it by tracking one by one.
                tracks = []
                for name, _, s in part:
                    try:
                        tracks.append(track(s, **opts))
                    except InputError as e:
                        tracks.append(None)
                        failed.append((name, str(e)))
                        print(f"hjm: {e}", file=sys.stderr)
            for (name, d, s), tr in zip(part, tracks, strict=True):
                if tr is None:
                    continue
                path = output_path(folder, d, out)
                path.parent.mkdir(parents=True, exist_ok=True)
                tr.save(path)
                rows.append(_summary_row(name, path, s, s.arm))
    finally:
        if bar is not None:
            bar.close()


def write_summary(out: Path, rows, failed, arm: str) -> None:
    """hjm-batch-summary.csv and .md: per-sequence errors and their unweighted mean."""
    names = joint_names(arm)
    wrists = names[2::3]  # each arm's wrist, whose error is also given per axis
    header = (
        ["sequence", "frames", "status"]
        + [f"{n}_mean_3d" for n in names]
        + [f"{w}_mean_{a}" for w in wrists for a in "xyz"]
    )
    blank = [""] * (len(header) - 3)
    table = []
    errs = []
    for name, frames, ev in rows:
        if ev is None:
            table.append([name, frames, "ok (no truth)"] + blank)
            continue
        vals = [ev[n]["mean_3d"] for n in names] + [v for w in wrists for v in ev[w]["mean"]]
        errs.append(vals)
        table.append([name, frames, "ok"] + [f"{v:.3f}" for v in vals])
    for name, why in failed:
        table.append([name, "", f"failed: {why}"] + blank)
    mean = np.mean(errs, 0) if errs else None
    if mean is not None:
        table.append([f"mean of {len(errs)}", "", ""] + [f"{v:.3f}" for v in mean])
    with atomic_output(out / "hjm-batch-summary.csv") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        w.writerows(table)
    with atomic_output(out / "hjm-batch-summary.md") as f:
        f.write("| " + " | ".join(header) + " |\n")
        f.write("|" + " --- |" * len(header) + "\n")
        for row in table:
            f.write("| " + " | ".join(str(c).replace("|", "/") for c in row) + " |\n")
