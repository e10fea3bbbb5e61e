"""`hjm track --dry-run`: what a run would do, without tracking (no JAX)."""

from __future__ import annotations

import numpy as np

from hjm_jax.data.calibration import to_camera_frame
from hjm_jax.settings_file import settings_to_toml
from hjm_jax.tracking.options import RunOptions, memory_needed


def describe(seq, options: RunOptions) -> str:
    """The sequence's views, frames and size, the run's options and estimated memory, and the
    resolved settings as a TOML file `--config` reads back."""
    lines = [
        f"# sequence {seq.name}: {seq.num_frames} frames, {seq.num_views} view(s), arm {seq.arm}"
        + (", with truth" if seq.truth is not None else "")
    ]
    shoulder = np.asarray(seq.init[0], float)
    untangle = options.settings.likelihood.keypoint_untangle_time
    untangled = seq.untangled_in_time() if untangle else seq
    for i, (view, cam) in enumerate(zip(seq.views, seq.cameras, strict=True)):
        w, h = cam.size
        depth = float(to_camera_frame(cam, shoulder)[2])
        kp = seq.keypoints[i] if seq.keypoints is not None else None
        seen = "no keypoints"
        if kp is not None:
            share = (kp[:, :, 0, :, 2] > 0).any(axis=1).mean(axis=0)  # per joint, any person
            seen = "keypoints " + "/".join(f"{100 * s:.0f}" for s in share) + " % detected"
            changed = np.any(untangled.keypoints[i] != kp, axis=(1, 2, 3, 4)).sum()
            if changed:
                seen += f", arms' labels swapped in {changed} frames (put right before tracking)"
        lines.append(
            f"#   view {i}: {view.name}, {w}x{h} px, fx {cam.K[0, 0]:.1f}, "
            f"shoulder {depth:.0f} mm in front of the camera, {seen}"
        )
    need = memory_needed(
        options.particles, options.method, options.root, options.settings, seq.num_views
    )
    h, w = seq.padded_shape
    frames = options.chunk_size * seq.num_views * h * w * 4
    lines += [
        f"# method {options.method}, root {options.root}, N={options.particles} per joint, "
        f"seed {options.seed}, {options.chunk_size} frames per chunk",
        f"# estimated memory: {(need + frames) / 2**20:.0f} MiB "
        f"(filter step {need / 2**20:.0f} MiB, frame chunk {frames / 2**20:.0f} MiB)",
        *([smooth_line(seq, options)] if options.smooths(seq) else []),
        "# resolved settings (a file --config reads):",
        settings_to_toml(options.settings).rstrip("\n"),
    ]
    return "\n".join(lines)


def smooth_line(seq, options: RunOptions) -> str:
    """The backward pass's host memory (`RunOptions.smooth_bytes`)."""
    why = "--smooth" if options.smooth else "by default with keypoints; --no-smooth leaves it out"
    return (
        f"# backward pass ({why}): the particles of every frame kept on the host, "
        f"{options.smooth_bytes(seq) / 2**20:.1f} MiB for this video"
    )
