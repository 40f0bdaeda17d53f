"""lightfit: inverse lighting in JAX.

Given photographs of an object whose mesh, camera and material are known, recover the lights that lit it.
The public surface is re-exported here; modules are free to change behind it.
"""

from lightfit.effects import Effects, traced_primitives, traced_terms
from lightfit.engine import solve_rig
from lightfit.fitting import (
    BatchStats,
    fit,
    fit_batch,
    fit_captures,
    fit_observations,
    fit_problem,
    fit_shadowed,
    prepare,
)
from lightfit.geometry import angle_between_deg
from lightfit.numerics import safe_norm, safe_normalize, safe_pow
from lightfit.options import FitOptions
from lightfit.params import FreeParameters, Parameterization
from lightfit.photometric import PerImageOptions, PerImageResult, fit_capture_per_image, fit_per_image_lights
from lightfit.problem import Observation, Problem, build_problem
from lightfit.raster import (
    GBuffer,
    Surface,
    concatenate_gbuffers,
    gbuffer_from_normal_map,
    rasterize,
    silhouette_band,
)
from lightfit.render import render, render_gbuffer
from lightfit.report import fit_report, result_to_json
from lightfit.result import FitResult
from lightfit.scene import (
    AmbientLight,
    AreaLight,
    Camera,
    DirectionalLight,
    InvalidSceneError,
    LightRig,
    Material,
    Mesh,
    PointLight,
    Scene,
    SHLight,
    area_light_axes,
    area_samples_for,
    intrinsics,
)
from lightfit.sensor import NoiseModel, Sensor, linear_to_srgb, srgb_to_linear
from lightfit.shading import (
    area_light_samples,
    environment_basis,
    shade,
    shade_environment,
    shade_light,
    shade_surface,
)
from lightfit.shadows import needs_shadows, with_visibility
from lightfit.uncertainty import CramerRaoBound, cramer_rao_bound

__version__ = "0.1.0"

__all__ = [
    "AmbientLight", "AreaLight", "BatchStats", "Camera", "CramerRaoBound", "DirectionalLight", "Effects",
    "FitOptions", "FitResult", "FreeParameters", "GBuffer", "InvalidSceneError", "LightRig", "Material",
    "Mesh", "NoiseModel", "Observation", "Parameterization", "PointLight", "Problem", "SHLight", "Scene",
    "Sensor", "Surface", "angle_between_deg", "area_light_axes", "area_light_samples", "area_samples_for",
    "build_problem",
    "concatenate_gbuffers", "cramer_rao_bound", "fit", "fit_batch", "fit_captures", "fit_observations",
    "fit_problem", "fit_report", "fit_shadowed", "intrinsics", "linear_to_srgb", "needs_shadows", "prepare",
    "rasterize", "render",
    "render_gbuffer", "result_to_json", "safe_norm", "safe_normalize", "safe_pow", "shade", "shade_light",
    "shade_environment", "environment_basis",
    "shade_surface", "solve_rig", "srgb_to_linear",
    "PerImageOptions", "PerImageResult", "fit_capture_per_image", "fit_per_image_lights",
    "gbuffer_from_normal_map", "silhouette_band",
    "traced_primitives", "traced_terms", "with_visibility", "__version__",
]
