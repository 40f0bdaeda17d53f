"""data_synth: synthetic capture folders for lightfit's tests and benchmarks.

Scenes from trimesh (`scenes`), camera and light rigs (`rigs`), camera noise (`noise`), rendering through
lightfit's forward model and writing capture folders (`writer`), the fixed named suite (`suite`) and the
``data-synth`` command (`cli`). The capture-folder format itself lives in `lightfit.capture`; see "The capture
folder" in README.md.
"""

from data_synth.noise import SHOT_GAIN_FACTOR, add_sensor_noise, apply_noise, decode, encode, noise_model
from data_synth.rigs import (
    camera_distance,
    direction_at,
    photometric_stereo_lights,
    place_light,
    random_material,
    random_rig,
    random_shininess,
    ring,
    scale_rig,
    single_view,
    view_direction,
)
from data_synth.scenes import SCENES, SceneGeometry, make_scene
from data_synth.suite import (
    TIERS,
    CaptureSpec,
    LightPlacement,
    build,
    get_spec,
    photometric_stereo,
    select,
    suite,
    write_photometric_stereo,
    write_spec,
    write_suite,
)
from data_synth.writer import (
    Synthesized,
    normalize_brightness,
    render_clean,
    stored_mesh,
    synthesize,
    write_synthesized,
)

__all__ = [
    "SCENES", "SHOT_GAIN_FACTOR", "TIERS", "CaptureSpec", "LightPlacement", "SceneGeometry", "Synthesized",
    "add_sensor_noise", "apply_noise", "build", "camera_distance", "decode", "direction_at", "encode",
    "get_spec", "make_scene", "noise_model", "normalize_brightness", "photometric_stereo",
    "photometric_stereo_lights", "place_light", "random_material", "random_rig", "random_shininess",
    "render_clean", "ring", "scale_rig", "select", "single_view", "stored_mesh", "suite", "synthesize",
    "view_direction", "write_photometric_stereo", "write_spec", "write_suite", "write_synthesized",
]
