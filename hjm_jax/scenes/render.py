"""The renderer behind `hjm synth`: a person drawn over a background through calibrated views.

I/O-side NumPy/OpenCV, never imported by the jitted core. Each frame is drawn with an ideal
pinhole camera (same focal length, no skew, no distortion) on a canvas large enough to cover
the real view, then resampled into the real camera's pixels with one `cv2.remap` whose map
inverts skew and lens distortion exactly. So straight 3D edges stay straight where they
should, and a joint lands where `cv2.projectPoints` (plus the skew term) says.

Body parts are capsules (cylinders with round ends) painted far to near; sleeves carry a
texture fixed to the limb and cylinder shading, so the arm's appearance moves with it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from hjm_jax.data.calibration import Camera
from hjm_jax.data.geometry import undistort_normalised
from hjm_jax.data.opencv import cv2

# Body points a motion may give; the arm's three joints are always there.
BODY_POINTS = (
    "neck",
    "head",
    "pelvis",
    "left_shoulder",
    "left_elbow",
    "left_wrist",
    "left_hip",
    "right_hip",
)
# (from, to, radius mm, texture) of every capsule; textures index `Look.textures`.
LIMBS = (
    ("pelvis", "neck", 150.0, 0),
    ("right_hip", "left_hip", 120.0, 0),
    ("right_shoulder", "left_shoulder", 70.0, 0),
    ("neck", "head", 55.0, 3),
    ("right_shoulder", "right_elbow", 48.0, 1),
    ("right_elbow", "right_wrist", 38.0, 2),
    ("left_shoulder", "left_elbow", 48.0, 1),
    ("left_elbow", "left_wrist", 38.0, 2),
)
HEAD_RADIUS = 105.0
HAND_RADIUS = 45.0
# Round parts: (point, radius mm), textured as skin.
BLOBS = (("head", HEAD_RADIUS), ("right_wrist", HAND_RADIUS), ("left_wrist", HAND_RADIUS))


def complete_body(points: dict[str, np.ndarray], arm: str = "right") -> dict[str, np.ndarray]:
    """Fill in missing body points (T, 3) from the arm, for a person facing -y, +z up.

    The arm given is `arm`; the other side is mirrored across the body's midline.
    """
    out = dict(points)
    side = -1.0 if arm == "right" else 1.0  # the given shoulder's x offset from the midline
    s = out[f"{arm}_shoulder"]
    other = "left" if arm == "right" else "right"
    across = np.array([-side, 0.0, 0.0])
    up = np.array([0.0, 0.0, 1.0])
    neck = out.setdefault("neck", s + 180.0 * across + 40.0 * up)
    out.setdefault(f"{other}_shoulder", s + 360.0 * across)
    out.setdefault("head", neck + 230.0 * up)
    pelvis = out.setdefault("pelvis", neck - 560.0 * up)
    out.setdefault(f"{arm}_hip", pelvis - 120.0 * across)
    out.setdefault(f"{other}_hip", pelvis + 120.0 * across)
    os_ = out[f"{other}_shoulder"]
    out.setdefault(f"{other}_elbow", os_ - 290.0 * up + 40.0 * across)
    out.setdefault(
        f"{other}_wrist", out[f"{other}_elbow"] - 250.0 * up + 30.0 * np.array([0, -1.0, 0])
    )
    return out


@dataclass
class Look:
    """Colours and textures of the person: torso, upper sleeve, lower sleeve, head/skin."""

    base: np.ndarray  # (4, 3) RGB float
    stripe: np.ndarray  # (4, 3)
    stripes: np.ndarray  # (4,) stripes per limb length
    skin: np.ndarray  # (3,)

    @staticmethod
    def random(rng: np.random.Generator, clothing: str = "striped") -> Look:
        """A random look: "striped" (high-contrast textured sleeves, each part its own colour)
        or "plain" (one shirt colour with little texture, as real clothing mostly is)."""
        if clothing == "plain":
            return Look.plain(rng)
        base = rng.uniform(40, 220, (4, 3))
        stripe = np.clip(base + rng.choice([-1, 1], (4, 1)) * rng.uniform(50, 110, (4, 3)), 0, 255)
        skin = np.array([224.0, 172.0, 140.0]) * rng.uniform(0.6, 1.05)
        base[3], stripe[3] = skin, skin * 0.9
        return Look(base, stripe, rng.uniform(2.0, 6.0, 4), skin)

    @staticmethod
    def plain(rng: np.random.Generator) -> Look:
        """Plain clothing: torso and sleeves one common shirt colour (the sleeves a shade
        apart at most), a faint weave, and short sleeves (a bare forearm) one time in three."""
        shirt = SHIRTS[rng.integers(len(SHIRTS))] * rng.uniform(0.85, 1.15, 3)
        base = np.stack([shirt * rng.uniform(0.93, 1.07, 3) for _ in range(4)])
        skin = np.array([224.0, 172.0, 140.0]) * rng.uniform(0.45, 1.05)
        base[3] = skin
        if rng.random() < 1 / 3:
            base[2] = skin
        base = np.clip(base, 0, 255)
        stripe = np.clip(base * rng.uniform(0.94, 0.99), 0, 255)
        return Look(base, stripe, rng.uniform(6.0, 12.0, 4), skin)


# Common shirt colours (RGB): navy, grey, black, white, beige, olive, red, light blue, brown.
SHIRTS = np.array(
    [
        [40, 50, 90],
        [128, 128, 128],
        [35, 35, 38],
        [225, 225, 220],
        [200, 180, 150],
        [85, 95, 60],
        [170, 40, 45],
        [140, 170, 210],
        [110, 80, 60],
    ],
    np.float64,
)


class Occluder(NamedTuple):
    """A capsule in the world (e.g. a pole, a chair back) drawn in depth order with the body."""

    a: np.ndarray  # (3,) world mm
    b: np.ndarray  # (3,)
    radius: float  # mm
    colour: np.ndarray  # (3,) RGB


class ViewRenderer:
    """Draws frames for one camera: the ideal canvas, its background and the remap."""

    def __init__(self, camera: Camera, background: np.ndarray, margin: float = 0.15):
        self.camera = camera
        w, h = camera.size
        K = np.asarray(camera.K, np.float64)
        # Normalised undistorted coordinates of every output pixel: undo K (with skew), then
        # invert the distortion with OpenCV's iterative solver.
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        yd = (v - K[1, 2]) / K[1, 1]
        xd = (u - K[0, 2] - K[0, 1] * yd) / K[0, 0]
        und = np.stack(undistort_normalised(xd, yd, np.asarray(camera.dist, np.float64)), -1)
        f = float(K[0, 0])
        lo = und.reshape(-1, 2).min(0)
        hi = und.reshape(-1, 2).max(0)
        span = hi - lo
        lo, hi = lo - margin * span, hi + margin * span
        self.f = f
        self.origin = -lo * f  # ideal pixel of the optical axis
        self.canvas_size = (
            int(np.ceil((hi[0] - lo[0]) * f)) + 2,
            int(np.ceil((hi[1] - lo[1]) * f)) + 2,
        )
        self.map_x = (und[..., 0] * f + self.origin[0]).astype(np.float32)
        self.map_y = (und[..., 1] * f + self.origin[1]).astype(np.float32)
        cw, ch = self.canvas_size
        self.background = cv2.resize(background, (cw, ch), interpolation=cv2.INTER_AREA).astype(
            np.float32
        )
        gy, gx = np.mgrid[0:ch, 0:cw]
        self.grid_x = gx.astype(np.float32)
        self.grid_y = gy.astype(np.float32)

    def ideal(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ideal-canvas pixels (..., 2) and depths (...,) of world points (..., 3)."""
        x_cam = points @ np.asarray(self.camera.R).T + np.asarray(self.camera.t)
        z = np.maximum(x_cam[..., 2], 1.0)
        return x_cam[..., :2] / z[..., None] * self.f + self.origin, x_cam[..., 2]

    def _capsule(self, img, a, b, ra, rb, base, stripe, stripes, phase):
        """Paint one capsule from a to b (canvas px) with radii ra, rb in place."""
        r = max(ra, rb)
        cw, ch = self.canvas_size
        x0, y0 = max(int(min(a[0], b[0]) - r), 0), max(int(min(a[1], b[1]) - r), 0)
        x1, y1 = min(int(max(a[0], b[0]) + r) + 2, cw), min(int(max(a[1], b[1]) + r) + 2, ch)
        if x0 >= x1 or y0 >= y1:
            return
        px = self.grid_x[y0:y1, x0:x1] - np.float32(a[0])
        py = self.grid_y[y0:y1, x0:x1] - np.float32(a[1])
        d = (b - a).astype(np.float32)
        t = np.clip((px * d[0] + py * d[1]) * np.float32(1.0 / (float(d @ d) + 1e-9)), 0.0, 1.0)
        ex, ey = px - t * d[0], py - t * d[1]
        dist = np.sqrt(ex * ex + ey * ey)
        radius = np.float32(ra) + t * np.float32(rb - ra)
        mask = dist <= radius
        if not mask.any():
            return
        # Only the covered pixels: cylinder shading, lit from one side, and a texture fixed
        # to the limb (stripes along it, offset by a band around it).
        t, ex, ey, dist, radius = t[mask], ex[mask], ey[mask], dist[mask], radius[mask]
        s = np.minimum(dist / np.maximum(radius, 1e-6), 1.0)
        side = np.sign(ex * -d[1] + ey * d[0])
        shade = 0.5 + 0.5 * np.sqrt(1.0 - s * s) * (0.85 + 0.15 * side)
        stripe_on = (np.floor(t * stripes + phase + 0.3 * np.round(side * s * 2)) % 2) == 1
        colour = np.where(stripe_on[:, None], stripe, base).astype(np.float32) * shade[:, None]
        img[y0:y1, x0:x1][mask] = colour

    def draw(
        self,
        body: dict[str, np.ndarray],
        look: Look,
        gain: float = 1.0,
        occluders: tuple[Occluder, ...] = (),
    ) -> np.ndarray:
        """The ideal canvas of one frame: background, body and occluders, far to near, RGB
        float."""
        img = self.background * gain
        parts = []  # (depth, phase, a, b, ra, rb, base, stripe, stripes)
        capsules = [(body[p], body[q], radius, tex) for p, q, radius, tex in LIMBS]
        capsules += [(body[n], body[n], radius, 3) for n, radius in BLOBS]
        for i, (p, q, radius, tex) in enumerate(capsules):
            colours = (look.base[tex], look.stripe[tex], look.stripes[tex])
            parts += self._part(p, q, radius, 0.37 * i, colours)
        for o in occluders:
            parts += self._part(o.a, o.b, o.radius, 0.0, (o.colour, o.colour * 0.95, 1.0))
        parts.sort(key=lambda item: -item[0])
        for _, phase, a, b, ra, rb, (base, stripe, stripes) in parts:
            self._capsule(img, a, b, ra, rb, base * gain, stripe * gain, stripes, phase)
        return img

    def _part(self, p, q, radius, phase, colours):
        """A capsule's canvas geometry, as a one-item list (none when behind the camera)."""
        (a, b), (za, zb) = self.ideal(np.stack([p, q]))
        if min(za, zb) <= 10.0:
            return []
        return [((za + zb) / 2, phase, a, b, radius * self.f / za, radius * self.f / zb, colours)]

    def finish(self, canvas: np.ndarray, rng: np.random.Generator, noise: float) -> np.ndarray:
        """Resample the ideal canvas into the real camera, add sensor noise, quantise."""
        out = cv2.remap(
            canvas, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        if noise > 0:
            out += self.noise(rng, noise)
        out += 0.5
        np.clip(out, 0, 255, out=out)
        return out.astype(np.uint8)

    def noise(self, rng: np.random.Generator, std: float) -> np.ndarray:
        """Gaussian sensor noise for one frame: a random shift of a bank of noise frames
        (drawing a fresh full frame of normals costs more than the rest of the frame)."""
        if getattr(self, "_bank", None) is None:
            w, h = self.camera.size
            self._bank = rng.standard_normal((4, h + 16, w + 16, 3), dtype=np.float32)
        k, dy, dx = rng.integers(4), rng.integers(16), rng.integers(16)
        w, h = self.camera.size
        return std * self._bank[k, dy : dy + h, dx : dx + w]


def procedural_background(height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    """A cluttered, textured RGB uint8 background: gradients, blobs, boxes and fine texture."""
    gy, gx = np.mgrid[0:height, 0:width].astype(np.float32)
    c0, c1 = rng.uniform(40, 200, 3), rng.uniform(40, 200, 3)
    ramp = (gx / width * 0.6 + gy / height * 0.4)[..., None]
    img = c0 * (1 - ramp) + c1 * ramp
    for _ in range(40):
        colour = rng.uniform(0, 255, 3)
        x, y = rng.uniform(0, width), rng.uniform(0, height)
        sx, sy = rng.uniform(0.02, 0.15) * width, rng.uniform(0.02, 0.2) * height
        if rng.random() < 0.5:
            mask = (np.abs(gx - x) < sx) & (np.abs(gy - y) < sy)
        else:
            mask = ((gx - x) / sx) ** 2 + ((gy - y) / sy) ** 2 < 1
        img[mask] = 0.35 * img[mask] + 0.65 * colour
    fine = rng.normal(0, 1, (height // 4 + 1, width // 4 + 1, 3)).astype(np.float32)
    fine = cv2.resize(fine, (width, height), interpolation=cv2.INTER_CUBIC)
    img = img + 18.0 * fine
    return np.clip(img, 0, 255).astype(np.uint8)


def render_view(
    camera: Camera,
    body: dict[str, np.ndarray],
    *,
    background: np.ndarray,
    look: Look,
    rng: np.random.Generator,
    noise: float = 2.5,
    drift: float = 0.0,
    blur: bool = False,
    occluders: tuple[Occluder, ...] = (),
) -> np.ndarray:
    """All frames (T, H, W, 3) uint8 RGB of one view of a body given as {point: (T, 3)}.

    `noise` is the sensor noise std (grey levels), `drift` the amplitude of a slow
    illumination change, `blur` adds motion blur (the average of the pose at t and t - 1/2).
    """
    view = ViewRenderer(camera, background)
    num = next(iter(body.values())).shape[0]
    w, h = camera.size
    frames = np.empty((num, h, w, 3), np.uint8)
    phase = rng.uniform(0, 2 * np.pi)
    for t in range(num):
        gain = 1.0 + drift * np.sin(2 * np.pi * t / max(num, 1) + phase)
        pose = {k: v[t] for k, v in body.items()}
        canvas = view.draw(pose, look, gain, occluders)
        if blur and t > 0:
            half = {k: 0.5 * (v[t] + v[t - 1]) for k, v in body.items()}
            canvas = 0.5 * (canvas + view.draw(half, look, gain, occluders))
        frames[t] = view.finish(canvas, rng, noise)
    return frames
