"""The pinhole camera with OpenCV distortion and skew, for one point, in JAX.

`project` takes one 3D point; callers `vmap` it over particles (and views). A camera is any
pytree with the fields of `hjm_jax.data.calibration.Camera` holding arrays; the formula itself is
`hjm_jax.data.calibration.project_points`, shared with the NumPy side.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from hjm_jax.data.calibration import Camera, project_points


def on_device(value) -> Float[Array, "..."]:
    """A host value as a float32 device array: converted on the host and put on the device
    as it is, so no small conversion program is compiled for it."""
    return jax.device_put(np.asarray(value, np.float32))


def to_device(camera: Camera) -> Camera:
    """A Camera with float32 JAX arrays (width and height as float32 scalars)."""
    return Camera(*(on_device(f) for f in camera))


def stack(cameras: list[Camera]) -> Camera:
    """Stack views into one Camera whose arrays have a leading view axis."""
    fields = zip(*cameras, strict=True)
    return to_device(Camera(*(np.stack([np.asarray(f) for f in field]) for field in fields)))


def project(
    camera: Camera, point: Float[Array, " 3"]
) -> tuple[Float[Array, " 2"], Bool[Array, ""]]:
    """Project one world point to pixels, as cv2.projectPoints but honouring skew.

    Args:
        camera: one view (arrays without a view axis).
        point: (3,) world position, mm.

    Returns:
        (uv, visible): pixel coordinates (2,), always finite, and whether the point is in
        front of the camera within the distortion model's range.
    """
    return project_points(camera, point, xp=jnp)
