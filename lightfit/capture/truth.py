"""``truth.json``: what data_synth knows about a synthetic capture (for tests and benchmarks). Read through
the same validation as ``scene.json`` (`Node`), so `lightfit check` and `lightfit fit` say the same thing
about a broken one."""

from __future__ import annotations

import os
from pathlib import Path

from lightfit.capture.nodes import Node, load_json
from lightfit.capture.serialize import (
    material_from_node,
    material_to_json,
    noise_to_json,
    rig_from_node,
    rig_to_json,
    write_json,
)
from lightfit.capture.types import COLOR_SPACES, FORMAT_VERSION, TRUTH_FILE, Truth
from lightfit.sensor import NoiseModel


def read_truth(path: str | os.PathLike) -> Truth:
    """Read a ``truth.json`` (a file, or a capture folder holding one)."""
    path = Path(path)
    if path.is_dir():
        path = path / TRUTH_FILE
    label = str(path)
    top = Node(load_json(path, label), "", label)
    top.check_keys(("format_version", "scene", "seed", "rig", "material", "noise", "extra"))
    if top["format_version"].value != FORMAT_VERSION:
        raise top["format_version"].expected(str(FORMAT_VERSION))
    noise_node = top["noise"]
    noise_node.check_keys(("gain", "read_sigma", "bit_depth", "color_space"))
    noise = NoiseModel(gain=noise_node["gain"].number(nonnegative=True),
                       read_sigma=noise_node["read_sigma"].number(nonnegative=True),
                       bit_depth=noise_node["bit_depth"].integer(),
                       srgb=noise_node["color_space"].choice(COLOR_SPACES) == "srgb")
    seed = top["seed"].value if top.has("seed") else None
    if seed is not None:
        seed = top["seed"].integer()
    extra = top["extra"].obj() if top.has("extra") else {}
    return Truth(rig=rig_from_node(top["rig"]), material=material_from_node(top["material"]), noise=noise,
                 seed=seed, scene=top["scene"].string() if top.has("scene") else "", extra=dict(extra))


def truth_to_json(truth: Truth) -> dict:
    return {"format_version": FORMAT_VERSION, "scene": truth.scene, "seed": truth.seed,
            "rig": rig_to_json(truth.rig), "material": material_to_json(truth.material),
            "noise": noise_to_json(truth.noise) | {"bit_depth": truth.noise.bit_depth,
                                                   "color_space": "srgb" if truth.noise.srgb else "linear"},
            "extra": truth.extra}


def write_truth(path: str | os.PathLike, truth: Truth) -> Path:
    """Write ``truth.json`` (a file path, or a folder to write it into) atomically."""
    path = Path(path)
    return write_json(path / TRUTH_FILE if path.is_dir() else path, truth_to_json(truth))


def read_truth_if_present(folder: str | os.PathLike) -> Truth | None:
    """A capture folder's ``truth.json`` when it has one, else ``None``: the one way the command reads it
    (``lightfit check`` and ``lightfit fit`` agree about a broken one: `CaptureError`, naming the field)."""
    path = Path(folder) / TRUTH_FILE
    return read_truth(path) if path.exists() else None
