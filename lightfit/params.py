"""Free parameters: a flat O(1)-scaled vector ``theta`` <-> (`LightRig`, `Material`).

The parameterization is anchored at a rig and material (``theta = 0`` reproduces them exactly):

* directional light direction: ``normalize(d0 + a e1 + b e2)`` with ``(e1, e2)`` an orthonormal basis of the
  tangent plane at ``d0`` -- two degrees of freedom, no pole singularity, ``(a, b)`` in radians near 0;
* point-light position and area-light center: ``p0 + length_scale * offset`` (``length_scale`` = scene
  radius);
* intensities (per light and ambient, per RGB channel): ``I0 * exp(theta)`` with ``I0`` floored at ``1e-4`` of
  the rig's largest intensity (``1e-9`` when re-anchored at a solution for its numbers: `INTENSITY_FLOOR`,
  `SOLUTION_INTENSITY_FLOOR`), so intensities stay positive and ``theta`` is a relative change. Positivity
  matters: with a linear map a multi-light fit can trade a negative light against a brighter one and settle in
  a false minimum. The price is that an intensity that is truly zero (a light behind the object) sits at
  ``theta -> -inf``; its column of the Jacobian then vanishes and `lightfit.uncertainty` flags it;
* shininess: ``n = 1 + (n0 - 1) * exp(theta)``, so ``n >= 1``;
* optional specular scale ``ks = ks0 * exp(theta)`` and albedo scale ``kd = kd0 * exp(theta)``;
* SH environment coefficients (`lightfit.scene.SHLight`, ``(n, 3)``, signed): linear,
  ``L = L0 + s * theta`` (coefficient-major, RGB minor) with one scale ``s = max(max |L0|, 1e-6)``: the image
  is linear in them, so their Jacobian columns are exact basis images and they join the closed-form start.

Every ``exp`` here is `lightfit.numerics.safe_exp` (flat beyond ``theta = 30``), so no solver step, however
large, makes a value infinite.

Gauge: with the albedo scale free, only albedo x intensity is identifiable, so the intensity of light 0 is
held at its anchor value (`FreeParameters.held_intensity` says so and the report repeats it).
Gauge: an SH environment's band 0 and the constant ambient make the same image (up to ``ka / kd`` per
channel), so with an environment the ambient is not free (`FreeParameters` refuses both; `lightfit.fitting`
holds the ambient and says so): the constant ambient *is* the environment's ``L[0,0]``.

Re-anchoring at a solution (`Parameterization.anchored`) makes ``theta`` local coordinates there; the
covariance of ``theta`` at 0 is then in radians (directions), relative units (intensities, n - 1) and scene
radii (positions).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from lightfit.numerics import safe_exp, safe_normalize
from lightfit.scene import (
    AmbientLight,
    AreaLight,
    DirectionalLight,
    InvalidSceneError,
    LightRig,
    Material,
    PointLight,
    SHLight,
)
from lightfit.sh import COEFFICIENT_NAMES

# Intensities are anchored no lower than this fraction of the brightest one of the same units
# (see `intensity_scales`): a start or a solve's anchor, so that every log-intensity's Jacobian column is
# within the solver's reach (a closed-form start gives exact zeros).
INTENSITY_FLOOR = 1e-4
# Re-anchoring at a solution for its numbers (chi-square, covariance, the reported rig) floors far lower:
# below float32's resolution of the brightest term (~6e-8), so no image can see the floor. At 1e-4 a truly
# zero ambient term was reported (and its chi-square judged) at 1e-4 of the light, a bias of ~1 sigma per
# pixel at a read noise of 1e-4 of full scale: a correct fit of such a photo was called inadequate (reduced
# chi-square 1.72).
SOLUTION_INTENSITY_FLOOR = 1e-9
# Shininess anchors keep n0 - 1 at least this large, for the same reason.
_SHININESS_EXCESS_FLOOR = 1e-3


@dataclasses.dataclass(frozen=True)
class FreeParameters:
    """What a fit frees (static). The light kinds and their order come from the rig.

    Attributes:
        kinds: light kinds in order, e.g. ``("directional", "point")``.
        ambient: fit the ambient RGB intensity.
        shininess: fit the Phong exponent ``n``.
        ks: fit a scale of the specular reflectance ``ks``.
        albedo_scale: fit a scale of the diffuse albedo ``kd`` (then light 0's intensity is held: the gauge).
        environment: the SH order (0, 1 or 2) of a fitted environment (all its ``3 (order + 1)^2``
            coefficients free), or ``None`` for none. Excludes ``ambient`` (one gauge: module docstring).
    """

    kinds: tuple[str, ...]
    ambient: bool = True
    shininess: bool = True
    ks: bool = False
    albedo_scale: bool = False
    environment: int | None = None

    def __post_init__(self):
        if self.albedo_scale and not self.kinds:
            raise InvalidSceneError("fit: albedo_scale needs at least one light to fix the gauge")
        if self.environment is not None:
            if self.environment not in (0, 1, 2):
                raise InvalidSceneError(f"fit: environment order must be 0, 1 or 2, got {self.environment!r}")
            if self.ambient:
                raise InvalidSceneError("fit: the constant ambient is the SH environment's band 0; free one "
                                        "of them, not both (ambient=False with an environment)")

    @property
    def environment_size(self) -> int:
        """Number of free environment coefficients per channel (0 without an environment)."""
        return 0 if self.environment is None else (self.environment + 1) ** 2

    @property
    def held_intensity(self) -> int | None:
        """Index of the light whose intensity is held fixed for the albedo gauge, or ``None``."""
        return 0 if self.albedo_scale else None

    def layout(self) -> tuple[tuple[str, int], ...]:
        """``(name, size)`` of each block of ``theta``, in order."""
        blocks: list[tuple[str, int]] = []
        for index, kind in enumerate(self.kinds):
            prefix = f"lights[{index}]"
            blocks.append((f"{prefix}.direction" if kind == "directional" else f"{prefix}.position",
                           2 if kind == "directional" else 3))
            if self.held_intensity != index:
                blocks.append((f"{prefix}.intensity", 3))
        if self.ambient:
            blocks.append(("ambient.intensity", 3))
        if self.environment is not None:
            blocks.append(("environment.coefficients", 3 * self.environment_size))
        if self.shininess:
            blocks.append(("material.shininess", 1))
        if self.ks:
            blocks.append(("material.ks_scale", 1))
        if self.albedo_scale:
            blocks.append(("material.albedo_scale", 1))
        return tuple(blocks)

    @property
    def size(self) -> int:
        return sum(size for _, size in self.layout())

    def block_slices(self) -> dict[str, slice]:
        """Where each block of `layout` sits in ``theta``."""
        slices, offset = {}, 0
        for block, size in self.layout():
            slices[block] = slice(offset, offset + size)
            offset += size
        return slices

    def shading_dependencies(self, index: int) -> tuple[int, ...]:
        """Entries of ``theta`` that light ``index``'s unit-intensity image depends on: its geometry and the
        material's free parts (intensities only scale it)."""
        slices = self.block_slices()
        entries = []
        for block, where in slices.items():
            if block.startswith(f"lights[{index}].") and not block.endswith("intensity") \
                    or block.startswith("material."):
                entries.extend(range(where.start, where.stop))
        return tuple(sorted(entries))

    def names(self) -> tuple[str, ...]:
        """One name per entry of ``theta``: e.g. ``lights[0].direction.u``, ``ambient.intensity.g``."""
        component = {2: ("u", "v"), 3: ("r", "g", "b"), 1: ("",)}
        names = []
        for block, size in self.layout():
            if block == "environment.coefficients":
                names.extend(f"environment.{COEFFICIENT_NAMES[i]}.{c}" for i in range(size // 3)
                             for c in "rgb")
                continue
            labels = ("x", "y", "z") if block.endswith("position") else component[size]
            names.extend(f"{block}.{label}" if label else block for label in labels)
        return tuple(names)


def tangent_basis(direction: Float[Array, "3"]) -> Float[Array, "2 3"]:
    """An orthonormal basis ``(e1, e2)`` of the plane perpendicular to unit ``direction``."""
    d = safe_normalize(direction)
    helper = jnp.where(jnp.abs(d[0]) < 0.9, jnp.array([1.0, 0.0, 0.0], d.dtype),
                       jnp.array([0.0, 1.0, 0.0], d.dtype))
    e1 = safe_normalize(helper - jnp.dot(helper, d) * d)
    return jnp.stack([e1, jnp.cross(d, e1)])


class Parameterization(eqx.Module):
    """Maps ``theta`` (shape ``(free.size,)``) to a rig and material, anchored so ``theta = 0`` is the anchor.

    Build with `Parameterization.anchored`. All fields but ``free`` are arrays, so a batch of anchors can be
    vmapped (multi-start).
    """

    anchor_rig: LightRig
    anchor_material: Material
    bases: tuple[Float[Array, "2 3"] | None, ...]
    length_scale: Float[Array, ""]
    column_scale: Float[Array, " p"]
    free: FreeParameters = eqx.field(static=True)
    environment_scale: Float[Array, ""] | None = None

    @classmethod
    def anchored(cls, rig: LightRig, material: Material, free: FreeParameters,
                 length_scale: float | Array, intensity_floor: float = INTENSITY_FLOOR) -> Parameterization:
        """Anchor at ``rig``/``material``: normalizes directions and floors intensities (at
        `intensity_scales` with ``intensity_floor``: `INTENSITY_FLOOR` for starts and solves,
        `SOLUTION_INTENSITY_FLOOR` to re-anchor at a solution) and ``n - 1`` so that every log-parameter is
        finite."""
        if rig.kinds != free.kinds:
            raise InvalidSceneError(f"fit: rig has lights {rig.kinds}, "
                                    f"the free parameters expect {free.kinds}")
        if free.environment is not None and rig.environment_order != free.environment:
            raise InvalidSceneError(f"fit: the free parameters expect an SH environment of order "
                                    f"{free.environment}, the rig has {rig.environment_order}")
        light_floors, ambient_floor = intensity_scales(rig, intensity_floor)
        lights = []
        for light, floor in zip(rig.lights, light_floors, strict=True):
            light = eqx.tree_at(lambda li: li.intensity, light, floor)
            if isinstance(light, DirectionalLight):
                light = eqx.tree_at(lambda li: li.direction, light, safe_normalize(light.direction))
            lights.append(light)
        ambient = AmbientLight(ambient_floor) if free.ambient else rig.ambient
        material = material
        if free.shininess:
            material = eqx.tree_at(lambda m: m.shininess, material,
                                   jnp.maximum(material.shininess, 1.0 + _SHININESS_EXCESS_FLOOR))
        bases = tuple(tangent_basis(light.direction) if isinstance(light, DirectionalLight) else None
                      for light in lights)
        dtype = material.kd.dtype
        environment_scale = None
        if rig.environment is not None:
            environment_scale = environment_scale_of(rig.environment)
        return cls(LightRig(lights, ambient, rig.environment), material, bases,
                   jnp.asarray(length_scale, dtype), jnp.ones(free.size, dtype), free, environment_scale)

    def with_column_scale(self, column_scale: Float[Array, " p"]) -> Parameterization:
        """Rescale ``theta`` so that entry ``i`` is ``column_scale[i]`` times the local coordinate: with the
        Jacobian's column norms this is Jacobi scaling (optimistix's LM does none of its own), and a unit
        step in ``theta`` is then about one standard error."""
        return eqx.tree_at(lambda p: p.column_scale, self, column_scale)

    def unpack(self, theta: Float[Array, " p"]) -> tuple[LightRig, Material]:
        """The rig and material at ``theta``."""
        theta = theta / self.column_scale
        offset = 0

        def take(size):
            nonlocal offset
            block = theta[offset:offset + size]
            offset += size
            return block

        lights = []
        for index, (light, basis) in enumerate(zip(self.anchor_rig.lights, self.bases, strict=True)):
            if isinstance(light, DirectionalLight):
                light = eqx.tree_at(lambda li: li.direction, light,
                                    safe_normalize(light.direction + take(2) @ basis))
            elif isinstance(light, PointLight):
                light = eqx.tree_at(lambda li: li.position, light,
                                    light.position + self.length_scale * take(3))
            elif isinstance(light, AreaLight):
                light = eqx.tree_at(lambda li: li.center, light, light.center + self.length_scale * take(3))
            if self.free.held_intensity != index:
                light = eqx.tree_at(lambda li: li.intensity, light, light.intensity * safe_exp(take(3)))
            lights.append(light)
        ambient = self.anchor_rig.ambient
        if self.free.ambient:
            ambient = AmbientLight(ambient.intensity * safe_exp(take(3)))
        environment = self.anchor_rig.environment
        if self.free.environment is not None:
            n = self.free.environment_size
            environment = SHLight(environment.coefficients
                                  + self.environment_scale * take(3 * n).reshape(n, 3))
        material = self.anchor_material
        if self.free.shininess:
            n0 = material.shininess
            material = eqx.tree_at(lambda m: m.shininess, material, 1.0 + (n0 - 1.0) * safe_exp(take(1)[0]))
        if self.free.ks:
            material = eqx.tree_at(lambda m: m.ks, material, material.ks * safe_exp(take(1)[0]))
        if self.free.albedo_scale:
            material = eqx.tree_at(lambda m: m.kd, material, material.kd * safe_exp(take(1)[0]))
        return LightRig(lights, ambient, environment), material

    def zeros(self) -> Float[Array, " p"]:
        return jnp.zeros(self.free.size, self.anchor_material.kd.dtype)


def environment_scale_of(environment: SHLight) -> Float[Array, ""]:
    """The environment's parameter scale ``max(max |L0|, 1e-6)``: the coefficient change of a unit step of
    its (linear) parameters at the anchor. Jit-able."""
    return jnp.maximum(jnp.max(jnp.abs(environment.coefficients)), 1e-6)


def intensity_scales(rig: LightRig, floor: float = INTENSITY_FLOOR
                     ) -> tuple[tuple[Float[Array, "3"], ...], Float[Array, "3"]]:
    """Per light and for the ambient term, the ``(3,)`` floored intensity ``max(|I|, floor * peak)``: the
    anchor value, and so the intensity change of a unit step of the log-parameter there.

    ``peak`` is the largest intensity *in the same units* (1e-12 if all are zero): ambient and directional
    lights are irradiances, a point light's intensity is an irradiance times distance squared and an area
    light's a radiance, so one peak across kinds would be meaningless. (It was: a point light 1000 radii away
    has intensity ~1e6, which floored the ambient term at ~100, 2000 times the true value, and the fit ended
    with a reduced chi-square of 14000.)"""
    units = {"directional": "irradiance", "point": "point", "area": "area"}
    terms = [(units[light.kind], light.intensity)
             for light in rig.lights] + [("irradiance", rig.ambient.intensity)]
    floors = {}
    for unit in sorted({unit for unit, _ in terms}):  # a fixed trace order
        peak = jnp.max(jnp.abs(jnp.stack([intensity for u, intensity in terms if u == unit])))
        floors[unit] = floor * jnp.maximum(peak, 1e-12)
    floored = [jnp.maximum(jnp.abs(intensity), floors[unit]) for unit, intensity in terms]
    return tuple(floored[:-1]), floored[-1]


def natural_units(rig: LightRig, material: Material, free: FreeParameters, length_scale,
                  intensity_floor: float = INTENSITY_FLOOR) -> tuple[Float[Array, " p"], Float[Array, " p"]]:
    """Per ``theta`` entry, for a parameterization anchored at ``rig``/``material``: the natural value (tilts
    0, since the direction is reported as a vector; intensities linear RGB; positions world units; ``n``;
    scales 1) and the factor from local units to natural units (degrees per radian for tilts,
    `intensity_scales` for intensities, the value for the log-scales, ``length_scale`` for positions,
    ``n - 1`` for shininess; ``intensity_floor`` as the anchor's). Jit-able (the engine computes them on the
    device)."""
    dtype = material.kd.dtype
    values: list = []
    scale: list = []

    def add(value, factor):
        values.append(jnp.broadcast_to(jnp.asarray(value, dtype),
                                       jnp.shape(jnp.asarray(factor, dtype))).reshape(-1))
        scale.append(jnp.asarray(factor, dtype).reshape(-1))

    light_scales, ambient_scale = intensity_scales(rig, intensity_floor)
    for index, light in enumerate(rig.lights):
        if isinstance(light, DirectionalLight):
            add(jnp.zeros(2, dtype), jnp.full(2, np.degrees(1.0), dtype))
        else:
            add(light.position if isinstance(light, PointLight) else light.center,
                jnp.full(3, 1.0, dtype) * length_scale)
        if free.held_intensity != index:
            add(light.intensity, light_scales[index])
    if free.ambient:
        add(rig.ambient.intensity, ambient_scale)
    if free.environment is not None:
        coefficients = rig.environment.coefficients
        add(coefficients, jnp.broadcast_to(environment_scale_of(rig.environment), coefficients.shape))
    if free.shininess:
        add(material.shininess, material.shininess - 1.0)
    for enabled in (free.ks, free.albedo_scale):
        if enabled:
            add(jnp.ones(1, dtype), jnp.ones(1, dtype))
    if not values:
        return jnp.zeros(0, dtype), jnp.zeros(0, dtype)
    return jnp.concatenate(values), jnp.concatenate(scale)
