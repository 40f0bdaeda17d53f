"""Capture folders (``format_version`` 1): the one reader, the one writer, and JSON for lights and materials.

A capture folder holds everything a fit needs about one object: its mesh, its known material, the light rig to
fit (kinds and counts, optional initial guesses), the sensor (color space, bit depth, exposure, optional noise
calibration) and its photographs with their cameras. The format is described field by field in
"The capture folder" in README.md; in short::

    capture/
      scene.json          the description (required)
      mesh.ply            any mesh trimesh reads: .obj .ply .stl .glb ...
      texture.png         optional sRGB 8-bit albedo texture (needs mesh UVs)
      images/view_000.png 8/16-bit PNG (sRGB unless the sensor is linear) or float32 EXR/TIFF (linear)
      masks/view_000.png  optional 8-bit masks, nonzero = use the pixel
      transforms.json     optional NeRF-style cameras instead of per-image cameras in scene.json
      truth.json          written by data_synth only: the true rig, for tests and benchmarks

Every problem with a capture raises `CaptureError` (a ``ValueError``) whose message names the file, the JSON
path of the field and what was expected, e.g.
``scene.json: images[2].camera.K: expected a 3x3 array of numbers, got [[1, 2]]``. Values are validated here,
where data enters the library; nothing downstream (and nothing inside ``jit``) checks them again.

File paths inside ``scene.json`` are relative to the folder; absolute paths and paths that leave the folder
(``..``, or a symbolic link pointing outside) are refused.

Modules (small, one seam each; every public name is re-exported here):

``types``      `Capture`, `View`, `LightSpec`, `Truth`, `CaptureError`, format constants
``nodes``      JSON navigation and validation (`Node`, `load_json`, `resolve_inside`)
``serialize``  lights, rigs, materials, cameras to and from JSON; `dumps_json`, `write_json`
``atomic``     the one atomic-write helper for files and folders (modes follow the umask)
``truth``      ``truth.json``: `read_truth`, `write_truth`, `truth_to_json`
``images``     photos and masks through OpenCV (imported only by the modules below)
``meshes``     meshes through trimesh
``normal_maps``  normal-map geometry (``scene.json``'s ``normal_map``: ``.npy`` arrays and a mask PNG)
``reader``     `read_capture`
``writer``     `write_capture`, `check_destination`
``environment`` SH environment export (JSON + ARCore layout, lat-long PNG and EXR/TIFF), lat-long reading

``types``, ``nodes``, ``serialize``, ``atomic`` and ``truth`` import neither OpenCV nor trimesh, so
``lightfit.report`` can build JSON without them; the names of ``images``, ``meshes``, ``reader`` and
``writer`` are loaded on first use (``from lightfit.capture import read_capture`` works as usual).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from lightfit.capture.atomic import atomic_folder, atomic_path, replace_folder, write_bytes, write_text
from lightfit.capture.serialize import (
    camera_from_json,
    camera_to_json,
    camera_to_opengl,
    dumps_json,
    environment_from_json,
    environment_to_json,
    light_from_json,
    light_to_json,
    material_from_json,
    material_to_json,
    rig_from_json,
    rig_to_json,
    write_json,
)
from lightfit.capture.truth import read_truth, read_truth_if_present, truth_to_json, write_truth
from lightfit.capture.types import (
    FORMAT_VERSION,
    SCENE_FILE,
    TRUTH_FILE,
    Capture,
    CaptureError,
    LightSpec,
    NormalMap,
    Truth,
    View,
)

if TYPE_CHECKING:
    from lightfit.capture.environment import read_latlong, write_environment
    from lightfit.capture.images import (
        encode_image,
        float_image_suffix,
        is_jpeg,
        read_image,
        read_mask,
        write_image,
        write_mask,
    )
    from lightfit.capture.meshes import load_mesh
    from lightfit.capture.normal_maps import read_normal_map, write_normal_map
    from lightfit.capture.reader import MIN_SIGNAL_PIXELS, read_capture, require_signal
    from lightfit.capture.writer import check_destination, write_capture

# Names whose modules import OpenCV or trimesh: loaded on first access (PEP 562).
_LAZY = {
    "encode_image": "images", "float_image_suffix": "images", "is_jpeg": "images", "read_image": "images",
    "read_mask": "images", "write_image": "images", "write_mask": "images",
    "load_mesh": "meshes",
    "read_normal_map": "normal_maps", "write_normal_map": "normal_maps",
    "MIN_SIGNAL_PIXELS": "reader", "read_capture": "reader", "require_signal": "reader",
    "check_destination": "writer", "write_capture": "writer",
    "read_latlong": "environment", "write_environment": "environment",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f"lightfit.capture.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'lightfit.capture' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)


__all__ = [
    "FORMAT_VERSION", "MIN_SIGNAL_PIXELS", "SCENE_FILE", "TRUTH_FILE",
    "Capture", "CaptureError", "LightSpec", "NormalMap", "Truth", "View",
    "atomic_folder", "atomic_path", "replace_folder", "write_bytes", "write_text",
    "camera_from_json", "camera_to_json", "camera_to_opengl", "dumps_json", "environment_from_json",
    "environment_to_json", "light_from_json",
    "light_to_json",
    "material_from_json", "material_to_json", "rig_from_json", "rig_to_json", "write_json",
    "read_truth", "read_truth_if_present", "truth_to_json", "write_truth",
    "encode_image", "float_image_suffix", "is_jpeg", "read_image", "read_mask", "write_image", "write_mask",
    "load_mesh", "read_normal_map", "write_normal_map",
    "read_capture", "require_signal", "check_destination", "write_capture",
    "read_latlong", "write_environment",
]
