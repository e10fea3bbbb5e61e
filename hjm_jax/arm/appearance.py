"""Appearance: pixels of a limb rectangle, colour histograms and the Bhattacharyya coefficient.

Everything here is written for one region (one particle's rectangle); callers `vmap` it over
particles and views. Pixel coordinates follow OpenCV: the centre of pixel (i, j) is (j, i).

Frames live on the device as packed RGBA words, (H, W) uint32 with R in the low byte: one
gather fetches a pixel's three channels (gathering three separate bytes costs ten times
more on a CPU). `pack_rgb` makes them; `hjm_jax.data.sequence` packs on the host while decoding.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float, Int, UInt8, UInt32

# Histogram values live in [0, 256): channel value c falls in bin floor(c * bins / 256).
_RANGE = 256.0


def rectangle_points(
    start: Float[Array, " 2"],
    end: Float[Array, " 2"],
    *,
    height: float,
    n_along: int,
    n_across: int,
) -> tuple[Float[Array, " samples"], Float[Array, " samples"], Float[Array, " samples"]]:
    """Sample points (xs, ys) and kernel weights of the limb rectangle from `start` to `end`.

    The rectangle's length is the distance between the two projections and its height the
    seed's ArmHeight. Samples sit at cell centres of an n_along x n_across grid; their weights
    fall off across the limb (Epanechnikov), the region-based weighted histogram's kernel.
    x and y are kept as separate arrays: a trailing axis of size 2 vectorises badly on a CPU.
    """
    d = end - start
    length = jnp.sqrt(jnp.sum(d * d) + 1e-12)
    ok = length > 1e-3
    nx = jnp.where(ok, -d[1] / length, 0.0)
    ny = jnp.where(ok, d[0] / length, 1.0)
    a = ((jnp.arange(n_along, dtype=d.dtype) + 0.5) / n_along)[:, None]
    b = ((jnp.arange(n_across, dtype=d.dtype) + 0.5) / n_across - 0.5)[None, :]
    xs = start[0] + a * d[0] + (height * b) * nx
    ys = start[1] + a * d[1] + (height * b) * ny
    w = jnp.broadcast_to(1.0 - (2.0 * b) ** 2 + 1.0 / n_across, (n_along, n_across))
    return xs.reshape(-1), ys.reshape(-1), w.reshape(-1)


def square_points(
    centre: Float[Array, " 2"], *, side: float, n: int
) -> tuple[Float[Array, " samples"], Float[Array, " samples"], Float[Array, " samples"]]:
    """Sample points (xs, ys) of an axis-aligned square around `centre`, weights peaked at
    the centre."""
    g = (jnp.arange(n, dtype=centre.dtype) + 0.5) / n - 0.5
    gx, gy = g[None, :], g[:, None]
    xs = jnp.broadcast_to(centre[0] + side * gx, (n, n))
    ys = jnp.broadcast_to(centre[1] + side * gy, (n, n))
    w = (1.0 - (2.0 * gx) ** 2 + 1.0 / n) * (1.0 - (2.0 * gy) ** 2 + 1.0 / n)
    return xs.reshape(-1), ys.reshape(-1), w.reshape(-1)


def pack_rgb(image: UInt8[Array, "... 3"]) -> UInt32[Array, "..."]:
    """Pack RGB bytes into one uint32 per pixel (R | G << 8 | B << 16)."""
    c = image.astype(jnp.uint32)
    return c[..., 0] | (c[..., 1] << 8) | (c[..., 2] << 16)


def unpack_rgb(words: UInt32[Array, "..."]) -> Float[Array, "... 3"]:
    """Channels (float32, 0..255) of packed pixels."""
    mask = jnp.uint32(255)
    channels = [words & mask, (words >> 8) & mask, (words >> 16) & mask]
    return jnp.stack(channels, -1).astype(jnp.float32)


def in_view(size, xs, ys):
    """Which samples lie in a view of `size` (..., 2) = (width, height)."""
    w, h = size[..., 0], size[..., 1]
    return (xs >= 0.0) & (ys >= 0.0) & (xs <= w - 1.0) & (ys <= h - 1.0)


def sample_words(
    image: UInt32[Array, "height width"],
    size: Float[Array, " 2"],
    xs: Float[Array, " samples"],
    ys: Float[Array, " samples"],
) -> tuple[UInt32[Array, " samples"], Bool[Array, " samples"]]:
    """Packed pixels nearest to (xs, ys), and which samples are inside the view.

    `size` is (width, height) of the view's valid area: a padded frame of a smaller view is
    sampled only within its own image.
    """
    inside = in_view(size, xs, ys)
    col = jnp.round(jnp.clip(xs, 0.0, size[0] - 1.0)).astype(jnp.int32)
    row = jnp.round(jnp.clip(ys, 0.0, size[1] - 1.0)).astype(jnp.int32)
    # Clipped above, so the gather needs no bounds handling of its own.
    return image.reshape(-1).at[row * image.shape[1] + col].get(mode="promise_in_bounds"), inside


def sample_image(
    image: UInt32[Array, "height width"],
    size: Float[Array, " 2"],
    xs: Float[Array, " samples"],
    ys: Float[Array, " samples"],
    *,
    interpolation: str = "bilinear",
) -> tuple[Float[Array, "samples 3"], Bool[Array, " samples"]]:
    """Colours (float32, 0..255) of packed `image` at sub-pixel (xs, ys), and which are inside."""
    if interpolation == "nearest":
        words, inside = sample_words(image, size, xs, ys)
        return unpack_rgb(words), inside
    inside = in_view(size, xs, ys)
    colours = _sample_packed(
        image.reshape(-1), 0, image.shape[1], size[0], size[1], xs, ys, "bilinear"
    )
    return colours, inside


def _normalise(hist: Float[Array, " bins"]) -> Float[Array, " bins"]:
    total = jnp.sum(hist)
    return hist / jnp.where(total > 0, total, 1.0)


def bin_index(colours: Float[Array, "samples 3"], bins: int) -> jax.Array:
    """Joint RGB bin of each colour: r * bins^2 + g * bins + b."""
    per = jnp.clip(jnp.floor(colours * (bins / _RANGE)), 0, bins - 1).astype(jnp.int32)
    return (per[:, 0] * bins + per[:, 1]) * bins + per[:, 2]


def word_bins(words: UInt32[Array, " samples"], bins: int) -> jax.Array:
    """`bin_index` of packed integer pixels, in integer arithmetic: floor(c * bins / 256)
    is (c * bins) >> 8 exactly for c in 0..255."""
    per = [(((words >> shift) & jnp.uint32(255)) * jnp.uint32(bins)) >> 8 for shift in (0, 8, 16)]
    return ((per[0] * bins + per[1]) * bins + per[2]).astype(jnp.int32)


def histogram_of_bins(
    cells: jax.Array, weights: Float[Array, " samples"], num_cells: int
) -> Float[Array, " cells"]:
    """Weighted histogram of cell indices (all in range), normalised to sum 1 (0 if empty)."""
    hist = jnp.zeros(num_cells, weights.dtype).at[cells].add(weights, mode="promise_in_bounds")
    return _normalise(hist)


def hard_histogram(
    colours: Float[Array, "samples 3"], weights: Float[Array, " samples"], bins: int
) -> Float[Array, " cells"]:
    """Weighted joint RGB histogram with bins^3 cells, normalised to sum 1 (0 if empty)."""
    return histogram_of_bins(bin_index(colours, bins), weights, bins**3)


def soft_assignment(
    values: Float[Array, " samples"], bins: int, bandwidth: float
) -> Float[Array, "samples bins"]:
    """Share of each value in each bin under a Gaussian kernel of std `bandwidth` bins.

    The share is the kernel's mass inside the bin, so the shares sum to 1 and tend to the
    hard indicator as the bandwidth shrinks. Smooth in the value, so histograms built from
    it have gradients with respect to the sampled positions.
    """
    width = _RANGE / bins
    inner = jnp.arange(1, bins, dtype=values.dtype) * width
    z = (inner[None, :] - values[:, None]) / (bandwidth * width)
    # The normal CDF through erf: four times cheaper here than `ndtr`, whose care for far
    # tails no share needs.
    cdf = 0.5 * (1.0 + lax.erf(z * (0.5**0.5)))
    ones = jnp.ones_like(values)[:, None]
    cdf = jnp.concatenate([jnp.zeros_like(ones), cdf, ones], axis=1)
    # erf's rounding can put two neighbouring CDF values an ulp out of order: a share is
    # never negative.
    return jnp.maximum(cdf[:, 1:] - cdf[:, :-1], 0.0)


def soft_histogram(
    colours: Float[Array, "samples 3"],
    weights: Float[Array, " samples"],
    bins: int,
    bandwidth: float,
) -> Float[Array, " cells"]:
    """Differentiable joint RGB histogram (kernel-weighted bins), normalised to sum 1."""
    r = soft_assignment(colours[:, 0], bins, bandwidth)
    g = soft_assignment(colours[:, 1], bins, bandwidth)
    b = soft_assignment(colours[:, 2], bins, bandwidth)
    hist = jnp.einsum("s,si,sj,sk->ijk", weights, r, g, b, precision=lax.Precision.HIGHEST)
    return _normalise(hist.reshape(-1))


def bhattacharyya(
    p: Float[Array, "... cells"], q: Float[Array, "... cells"]
) -> Float[Array, "..."]:
    """Bhattacharyya coefficient sum_b sqrt(p_b q_b) over the last axis: 1 for identical
    histograms, 0 for disjoint ones."""
    # sqrt has an infinite derivative at 0; empty cells contribute nothing either way.
    pq = p * q
    safe = pq > 0
    terms = jnp.where(safe, jnp.sqrt(jnp.where(safe, pq, 1.0)), 0.0)
    return jnp.clip(jnp.sum(terms, axis=-1), 0.0, 1.0)


def region_histogram(
    image: UInt32[Array, "height width"],
    size: Float[Array, " 2"],
    xs: Float[Array, " samples"],
    ys: Float[Array, " samples"],
    weights: Float[Array, " samples"],
    *,
    bins: int,
    kind: str = "hard",
    bandwidth: float = 0.5,
    interpolation: str = "bilinear",
) -> Float[Array, " cells"]:
    """Histogram of the pixels at (xs, ys) (samples outside the view get no weight)."""
    if kind == "hard" and interpolation == "nearest":
        # The fast path: packed words straight to bins in integer arithmetic.
        words, inside = sample_words(image, size, xs, ys)
        return histogram_of_bins(word_bins(words, bins), jnp.where(inside, weights, 0.0), bins**3)
    colours, inside = sample_image(image, size, xs, ys, interpolation=interpolation)
    weights = jnp.where(inside, weights, 0.0)
    if kind == "soft":
        return soft_histogram(colours, weights, bins, bandwidth)
    return hard_histogram(colours, weights, bins)


def region_histograms(
    frames: UInt32[Array, "views height width"],
    sizes: Float[Array, "views 2"],
    views: Int[Array, " regions"],
    xs: Float[Array, "regions samples"],
    ys: Float[Array, "regions samples"],
    weights: Float[Array, "regions samples"],
    *,
    bins: int,
    kind: str = "hard",
    bandwidth: float = 0.5,
    interpolation: str = "bilinear",
) -> Float[Array, "regions cells"]:
    """Histograms of many regions at once, region r sampled in view `views[r]`.

    The same numbers as `region_histogram` region by region, in one gather and one
    scatter-add for all of them: a joint's likelihood terms over every view are one call,
    which keeps the compiled program small. Regions with fewer samples are padded with
    zero-weight samples, which change no histogram.
    """
    num_regions, num_samples = xs.shape
    size = sizes[views][:, None, :]  # (R, 1, 2): each region's own view size
    w, h = size[..., 0], size[..., 1]
    weights = jnp.where(in_view(size, xs, ys), weights, 0.0)
    height, width = frames.shape[1], frames.shape[2]
    flat = frames.reshape(-1)
    base = (views * (height * width))[:, None]
    num_cells = bins**3
    offsets = (jnp.arange(num_regions, dtype=jnp.int32) * num_cells)[:, None]
    if kind == "hard" and interpolation == "nearest":
        words = region_words(frames, sizes, views, xs, ys)
        cells = word_bins(words.reshape(-1), bins).reshape(words.shape) + offsets
        return _scatter_histograms(cells, weights, num_regions, num_cells)
    colours = _sample_packed(flat, base, width, w, h, xs, ys, interpolation)
    if kind == "hard":
        cells = bin_index(colours.reshape(-1, 3), bins).reshape(xs.shape) + offsets
        return _scatter_histograms(cells, weights, num_regions, num_cells)
    shares = [
        soft_assignment(colours[..., c].reshape(-1), bins, bandwidth).reshape(
            num_regions, num_samples, bins
        )
        for c in range(3)
    ]
    hist = jnp.einsum(
        "rs,rsi,rsj,rsk->rijk", weights, *shares, precision=lax.Precision.HIGHEST
    ).reshape(num_regions, num_cells)
    return _normalise_rows(hist)


def region_words(
    frames: UInt32[Array, "views height width"],
    sizes: Float[Array, "views 2"],
    views: Int[Array, " regions"],
    xs: Float[Array, "regions samples"],
    ys: Float[Array, "regions samples"],
) -> UInt32[Array, "regions samples"]:
    """The packed words nearest to each sample, region r read in view `views[r]`."""
    size = sizes[views][:, None, :]
    height, width = frames.shape[1], frames.shape[2]
    col = jnp.round(jnp.clip(xs, 0.0, size[..., 0] - 1.0)).astype(jnp.int32)
    row = jnp.round(jnp.clip(ys, 0.0, size[..., 1] - 1.0)).astype(jnp.int32)
    base = (views * (height * width))[:, None]
    return frames.reshape(-1).at[base + row * width + col].get(mode="promise_in_bounds")


def region_colours(
    frames: UInt32[Array, "views height width"],
    sizes: Float[Array, "views 2"],
    views: Int[Array, " regions"],
    xs: Float[Array, "regions samples"],
    ys: Float[Array, "regions samples"],
    interpolation: str = "bilinear",
) -> tuple[Float[Array, "regions samples 3"], Bool[Array, "regions samples"]]:
    """Colours (0..255) at each sample, region r read in view `views[r]`, and which samples
    are inside their view."""
    size = sizes[views][:, None, :]
    height, width = frames.shape[1], frames.shape[2]
    base = (views * (height * width))[:, None]
    colours = _sample_packed(
        frames.reshape(-1), base, width, size[..., 0], size[..., 1], xs, ys, interpolation
    )
    return colours, in_view(size, xs, ys)


def _scatter_histograms(cells, weights, num_regions, num_cells):
    hist = jnp.zeros(num_regions * num_cells, weights.dtype)
    hist = hist.at[cells.reshape(-1)].add(weights.reshape(-1), mode="promise_in_bounds")
    return _normalise_rows(hist.reshape(num_regions, num_cells))


def _normalise_rows(hist: Float[Array, "regions cells"]) -> Float[Array, "regions cells"]:
    total = jnp.sum(hist, axis=-1, keepdims=True)
    return hist / jnp.where(total > 0, total, 1.0)


def _sample_packed(flat, base, width, w, h, xs, ys, interpolation):
    """Colours (..., 3) of packed pixels at sub-pixel (xs, ys), clamped into a w x h view
    that starts at word `base` of `flat` (rows `width` words apart)."""
    x = jnp.clip(xs, 0.0, w - 1.0)
    y = jnp.clip(ys, 0.0, h - 1.0)
    if interpolation == "nearest":
        col, row = jnp.round(x).astype(jnp.int32), jnp.round(y).astype(jnp.int32)
        return unpack_rgb(flat[base + row * width + col])
    x0f, y0f = jnp.floor(x), jnp.floor(y)
    fx, fy = (x - x0f)[..., None], (y - y0f)[..., None]
    x0, y0 = x0f.astype(jnp.int32), y0f.astype(jnp.int32)
    x1 = jnp.minimum(x0 + 1, (w - 1.0).astype(jnp.int32))
    y1 = jnp.minimum(y0 + 1, (h - 1.0).astype(jnp.int32))
    idx = jnp.stack([y0 * width + x0, y0 * width + x1, y1 * width + x0, y1 * width + x1])
    c = unpack_rgb(flat[jnp.asarray(base)[None] + idx])
    top = c[0] * (1.0 - fx) + c[1] * fx
    bottom = c[2] * (1.0 - fx) + c[3] * fx
    return top * (1.0 - fy) + bottom * fy
