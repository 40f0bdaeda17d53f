"""Environment files: export a fitted SH environment (JSON with the ARCore layout, lat-long PNG for viewing,
float lat-long EXR/TIFF for use) and read a lat-long HDR panorama (to project it onto SH).

Lat-long images follow `lightfit.sh.latlong_directions`: row 0 at the top, polar angle from world ``+y``,
the image center looking toward world ``-z``, ``+x`` to its right; each pixel holds the radiance arriving
from its direction, in the capture's linear units. The PNG is for eyes only: radiance divided by its 99th
percentile (clipped to ``[0, 1]``, negative ringing of the truncated series clipped to 0) and sRGB-encoded;
the float file holds the radiance itself.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lightfit import sh
from lightfit.capture.images import decode_image, float_image_suffix, write_image
from lightfit.capture.serialize import write_json
from lightfit.capture.types import CaptureError
from lightfit.scene import SHLight
from lightfit.sensor import linear_to_srgb_np

ENVIRONMENT_JSON = "environment.json"
ENVIRONMENT_PNG = "environment.png"
ENVIRONMENT_FLOAT = "environment"  # + float_image_suffix()


def write_environment(folder: str | Path, environment: SHLight, *, std=None, height: int = 64,
                      world_to_arcore: np.ndarray | None = None, extra: dict | None = None
                      ) -> dict[str, Path]:
    """Write ``environment.json`` (order, coefficients, ``coefficients_std`` when given, ``arcore_27``, the
    conventions in words), ``environment.png`` and the float lat-long image (``H x 2H``) into ``folder``.

    Returns:
        The paths written, by kind (``json``, ``png``, ``float``).
    """
    from lightfit.report import ENVIRONMENT_CONVENTION

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    coefficients = np.asarray(environment.coefficients, np.float64)
    image = sh.render_latlong(coefficients, height)
    float_path = folder / (ENVIRONMENT_FLOAT + float_image_suffix())
    write_image(float_path, image.astype(np.float32), bit_depth=32)
    positive = np.clip(image, 0.0, None)
    top = float(np.percentile(positive, 99.0))
    view = linear_to_srgb_np(np.clip(positive / top, 0.0, 1.0)) if top > 0 else np.zeros_like(image)
    png_path = write_image(folder / ENVIRONMENT_PNG, view, bit_depth=8)
    data = {"order": int(environment.order), "coefficients": coefficients.tolist(),
            "coefficients_std": None if std is None else std,
            "names": list(sh.COEFFICIENT_NAMES[:coefficients.shape[0]]),
            "arcore_27": sh.to_arcore(coefficients, world_to_arcore=world_to_arcore).tolist(),
            "convention": ENVIRONMENT_CONVENTION,
            "latlong": {"float": float_path.name, "png": png_path.name, "height": height, "width": 2 * height,
                        "frame": "row 0 up (+y); center column toward -z; +x right of center; radiance from "
                                 "each pixel's direction",
                        "png_scale": None if top <= 0 else 1.0 / top}}
    if world_to_arcore is not None:
        data["world_to_arcore"] = np.asarray(world_to_arcore, np.float64).tolist()
    if extra:
        data.update(extra)
    json_path = write_json(folder / ENVIRONMENT_JSON, data)
    return {"json": json_path, "png": png_path, "float": float_path}


def read_latlong(path: str | Path) -> np.ndarray:
    """A lat-long radiance panorama ``(H, W, 3)`` float64 linear from a float EXR/TIFF (8/16-bit PNGs are
    taken as sRGB and decoded). Raises `CaptureError` naming the file."""
    from lightfit.sensor import srgb_to_linear_np

    path = Path(path)
    pixels = decode_image(path, str(path))
    if pixels.ndim == 2:
        pixels = np.repeat(pixels[..., None], 3, axis=2)
    if pixels.ndim != 3 or pixels.shape[2] < 3:
        raise CaptureError(f"{path}: expected an RGB lat-long image, got shape {pixels.shape}")
    pixels = pixels[..., 2::-1]  # OpenCV's BGR(A) -> RGB
    if np.issubdtype(pixels.dtype, np.integer):
        pixels = srgb_to_linear_np(pixels.astype(np.float64) / np.iinfo(pixels.dtype).max)
    pixels = np.asarray(pixels, np.float64)
    if not np.all(np.isfinite(pixels)):
        raise CaptureError(f"{path}: the panorama has NaN or infinite values")
    return pixels
