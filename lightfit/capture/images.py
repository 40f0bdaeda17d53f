"""Photographs, masks and textures on disk, read and written with OpenCV (BGR on disk, RGB here).

OpenEXR support is enabled through ``OPENCV_IO_ENABLE_OPENEXR`` when this module is imported before OpenCV
reads its first EXR; OpenCV builds without OpenEXR (some pip wheels) read and write linear float32 TIFF
instead, which the capture format treats the same.
"""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")  # must be set before OpenCV opens its first EXR

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from lightfit.capture.atomic import atomic_path  # noqa: E402
from lightfit.capture.types import CaptureError  # noqa: E402


def float_image_suffix() -> str:
    """The suffix used for float32 (linear) images: ``.exr`` where OpenCV has OpenEXR, else ``.tiff``."""
    return ".exr" if cv2.haveImageWriter(".exr") else ".tiff"


def decode_image(path: Path, label: str) -> np.ndarray:
    if not path.is_file():
        raise CaptureError(f"{label}: file not found")
    data = np.fromfile(path, dtype=np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None or image.size == 0:
        hint = ""
        if path.suffix.lower() == ".exr" and not cv2.haveImageReader(str(path)):
            hint = " (this OpenCV build has no OpenEXR support; store float images as float32 TIFF)"
        raise CaptureError(f"{label}: cannot decode the image (unreadable, truncated or not an image){hint}")
    return image


JPEG_SIGNATURE = b"\xff\xd8\xff"


def is_jpeg(path: str | os.PathLike) -> bool:
    """Whether the file is a JPEG (by its first bytes, whatever its suffix)."""
    with open(path, "rb") as stream:
        return stream.read(len(JPEG_SIGNATURE)) == JPEG_SIGNATURE


def read_image(path: str | os.PathLike, *, bit_depth: int, width: int | None = None,
               height: int | None = None, label: str | None = None,
               allow_lossy: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Read an RGB photograph: ``(pixels (H, W, 3) float32, saturated (H, W) bool)``.

    ``pixels`` are stored values scaled to ``[0, 1]`` (code / max code; float files as stored). ``bit_depth``
    (8, 16, or 32 for float) must match the file. A 4th (alpha) channel is dropped.

    Raises:
        CaptureError: naming ``label`` (default: the path), for unreadable or truncated files, grayscale
            images, a bit depth other than ``bit_depth``, a size other than ``width x height``, NaN or Inf,
            and JPEG (lossy) files unless ``allow_lossy`` (their compression errors are not in the noise
            model).
    """
    path = Path(path)
    label = str(path) if label is None else label
    image = decode_image(path, label)
    if not allow_lossy and is_jpeg(path):
        raise CaptureError(f"{label}: a JPEG (lossy) image: its compression errors are not in the noise "
                           "model and would bias the fit; store photos as PNG (8/16-bit) or float EXR/TIFF")
    if image.ndim == 2 or image.shape[2] == 1:
        raise CaptureError(f"{label}: expected an RGB image, got a single-channel (grayscale) image")
    if image.shape[2] not in (3, 4):
        raise CaptureError(f"{label}: expected an RGB image, got {image.shape[2]} channels")
    rgb = image[..., 2::-1]  # BGR(A) -> RGB
    found = {np.dtype(np.uint8): 8, np.dtype(np.uint16): 16, np.dtype(np.float32): 32,
             np.dtype(np.float64): 32, np.dtype(np.float16): 32}.get(rgb.dtype)
    if found is None:
        raise CaptureError(f"{label}: unsupported pixel type {rgb.dtype}; expected 8/16-bit or float32")
    if found != bit_depth:
        kind = {8: "an 8-bit", 16: "a 16-bit", 32: "a float"}
        raise CaptureError(f"{label}: {kind[found]} image, but sensor.bit_depth is {bit_depth} "
                           f"(expected {kind[bit_depth]} image)")
    h, w = rgb.shape[:2]
    if (width is not None and w != width) or (height is not None and h != height):
        raise CaptureError(
            f"{label}: the image is {w}x{h} (width x height) but its camera is {width}x{height}")
    if found == 32:
        pixels = rgb.astype(np.float32)
        bad = ~np.isfinite(pixels)
        if bad.any():
            raise CaptureError(f"{label}: {int(bad.any(axis=2).sum())} pixels are NaN or infinite")
        saturated = np.any(pixels >= 1.0, axis=2)
    else:
        top = 2 ** found - 1
        saturated = np.any(rgb == top, axis=2)
        pixels = (rgb.astype(np.float32) / np.float32(top))
    return np.ascontiguousarray(pixels), saturated


def read_mask(path: str | os.PathLike, *, width: int, height: int, label: str | None = None) -> np.ndarray:
    """Read an 8-bit mask (nonzero = use); ``(H, W)`` bool. Raises `CaptureError` if it is unreadable, of the
    wrong size or covers no pixel."""
    path = Path(path)
    label = str(path) if label is None else label
    image = decode_image(path, label)
    if image.dtype != np.uint8:
        raise CaptureError(f"{label}: expected an 8-bit mask, got {image.dtype}")
    mask = image != 0 if image.ndim == 2 else np.any(image[..., :3] != 0, axis=2)
    if mask.shape != (height, width):
        raise CaptureError(f"{label}: the mask is {mask.shape[1]}x{mask.shape[0]} (width x height) "
                           f"but its camera is {width}x{height}")
    if not mask.any():
        raise CaptureError(f"{label}: the mask covers no pixels (all zero)")
    return mask


def encode_image(pixels: np.ndarray, bit_depth: int) -> np.ndarray:
    """Stored values in ``[0, 1]`` to the array written to disk: ``uint8``/``uint16`` codes (rounded) or
    float32. Integer arrays of the right dtype pass through."""
    pixels = np.asarray(pixels)
    if bit_depth == 32:
        return pixels.astype(np.float32)
    dtype = np.uint8 if bit_depth == 8 else np.uint16
    if pixels.dtype == dtype:
        return pixels
    if np.issubdtype(pixels.dtype, np.integer):
        raise CaptureError(f"image: {pixels.dtype} codes cannot be stored as {bit_depth}-bit")
    top = 2 ** bit_depth - 1
    return np.rint(np.clip(pixels, 0.0, 1.0) * top).astype(dtype)


def write_image(path: str | os.PathLike, pixels: np.ndarray, *, bit_depth: int) -> Path:
    """Write an RGB image (``(H, W, 3)``, RGB order) atomically; see `encode_image` for accepted values."""
    path = Path(path)
    data = encode_image(pixels, bit_depth)
    if data.ndim == 3:
        data = data[..., ::-1]  # RGB -> BGR
    with atomic_path(path) as temp:
        if not cv2.imwrite(str(temp), np.ascontiguousarray(data)):
            raise CaptureError(f"{path}: OpenCV could not write this image format")
    return path


def write_mask(path: str | os.PathLike, mask: np.ndarray) -> Path:
    """Write an ``(H, W)`` bool mask as an 8-bit PNG (255 = use the pixel) atomically."""
    path = Path(path)
    with atomic_path(path) as temp:
        if not cv2.imwrite(str(temp), np.asarray(mask, bool).astype(np.uint8) * 255):
            raise CaptureError(f"{path}: OpenCV could not write the mask")
    return path
