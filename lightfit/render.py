"""The forward model: ``image = sensor(shade(rasterize(mesh, camera), rig, material, effects))``."""

from __future__ import annotations

from jaxtyping import Array, Float

from lightfit.compiler import jit
from lightfit.effects import Effects
from lightfit.raster import GBuffer, rasterize
from lightfit.scene import Camera, LightRig, Material, Scene
from lightfit.sensor import Sensor
from lightfit.shading import shade
from lightfit.shadows import with_visibility


@jit(static_argnames=("effects",))
def render_gbuffer(gbuffer: GBuffer, rig: LightRig, material: Material, sensor: Sensor, effects: Effects
                   ) -> Float[Array, "... 3"]:
    """Shade and expose a G-buffer: pixel values ``(..., 3)`` in ``[0, 1]``, 0 on background.

    Jitted with ``effects`` static: new light or material values reuse the compiled program.
    """
    return sensor(shade(gbuffer, rig, material, effects))


def render(scene: Scene, camera: Camera, *, sensor: Sensor | None = None, effects: Effects | None = None,
           smooth_normals: bool = True, cull_backfaces: bool = False) -> Float[Array, "H W 3"]:
    """Render ``scene`` from ``camera`` to an ``(H, W, 3)`` image of sensor values in ``[0, 1]``.

    Args:
        scene: mesh, material and light rig.
        camera: OpenCV pinhole camera; ``H, W = camera.height, camera.width``.
        sensor: exposure and encoding; default linear with exposure 1.
        effects: the terms to trace; default `Effects.of(scene)` (per-pixel Phong; cast shadows for a
            non-convex mesh or several objects, their visibility computed here).
        smooth_normals, cull_backfaces: passed to `rasterize`.
    """
    sensor = Sensor() if sensor is None else sensor
    effects = Effects.of(scene) if effects is None else effects
    gbuffer = rasterize(scene.mesh, camera, smooth_normals=smooth_normals, cull_backfaces=cull_backfaces)
    if effects.shadows:  # visibility of the rig's lights, on the host (lightfit.shadows)
        gbuffer = with_visibility(gbuffer, scene.mesh, scene.rig, vertices=effects.shading == "vertex")
    return render_gbuffer(gbuffer, scene.rig, scene.material, sensor, effects)
