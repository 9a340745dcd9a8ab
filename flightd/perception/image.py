"""Image checks shared by every consumer of camera frames."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray


def checked_u8(image: Any) -> NDArray[np.uint8]:
    """`image` as HxW grey or HxWx3 BGR uint8 (HxWx1 squeezed), or ValueError saying what it is instead."""
    if image is None:
        raise ValueError("image is None")
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image must be a numpy array, is {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ValueError(f"image dtype is {image.dtype}, expected uint8 (HxWx3 BGR or HxW grey)")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        raise ValueError(f"image shape is {image.shape}, expected HxW, HxWx1 or HxWx3")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ValueError(f"image is empty, shape {image.shape}")
    return image
