"""Phong / Blinn-Phong shading of G-buffers, per pixel or per vertex, specialized to the scene's `Effects`.

For every point and light::

    I = ka * albedo * Ia + sum_k att_k * Ip_k * (kd * albedo * max(N.L, 0) + ks * max(R.V, 0)^n * [N.L > 0])

where ``albedo`` is the mesh's vertex color or texture multiplier (1 without either), with
``R = 2 (N.L) N - L`` (Phong) or ``(N.H)^n, H = normalize(L + V)`` (Blinn-Phong), per RGB channel.
``att`` is 1 for directional lights, ``1 / (c + l d + q d^2)`` for point lights and, for area lights, the
midpoint-rule weight of each sample (``cell_area * max(cos_emit, 0) / d^2``; see `AreaLight`).

With ``effects.shadows`` each light's term (each area-light sample's weight) is multiplied by its
visibility ``(..., S)``, carried by the surface (`Surface.visibility`, computed once outside the solve by
`lightfit.shadows`), in the ``"shadow"`` scope.

An SH environment (`lightfit.scene.SHLight`, coefficients ``L_i`` per channel, `lightfit.sh` for the basis
and frame) adds, per channel::

    kd * albedo * sum_i A_l L_i Y_i(N)  +  ks * sum_i h_l(n) L_i Y_i(R_v)          (R_v = 2 (N.V) N - V)

The first term is the exact irradiance of the band-limited environment (Ramamoorthi & Hanrahan's
clamped-cosine constants ``A_l``). The second is the Phong lobe ``max(R_v . w, 0)^n`` convolved with the
environment (Funk-Hecke, `lightfit.sh.phong_lobe`): the same lobe a directional light sees (``(R.V)^n`` with
``R`` the mirror of ``L`` equals ``(R_v.L)^n``), with one approximation: the factor ``[N.L > 0]`` is dropped,
so light from below the horizon that still falls in the lobe counts (small for ``n >~ 10`` away from grazing
views). Blinn-Phong uses the Phong lobe of exponent ``n / 4`` (the usual equivalence of the two lobes). Both
terms are linear in the coefficients (`environment_basis`).

Only the terms the `Effects` call for are traced; each sits in a named scope (`lightfit.effects.TERM_SCOPES`).
All functions are pure, jit-able and differentiable in every light and material parameter, with finite
gradients everywhere thanks to `lightfit.numerics`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from lightfit import sh
from lightfit.effects import Effects
from lightfit.numerics import dot, positive_part, safe_divide, safe_norm, safe_normalize, safe_pow
from lightfit.raster import GBuffer, Surface
from lightfit.scene import (
    AreaLight,
    DirectionalLight,
    LightRig,
    Material,
    PointLight,
    SHLight,
    area_light_axes,
)


def _reflected(normal, view_dir, to_light, kd, material: Material, effects: Effects):
    """Diffuse plus (if called for) specular reflectance for unit ``to_light`` ``(..., 3)``: ``(..., 3)``."""
    n_dot_l = dot(normal, to_light)
    with jax.named_scope("diffuse"):
        out = kd * positive_part(n_dot_l)[..., None]
    if effects.specular:
        with jax.named_scope("specular"):
            if effects.specular_model == "phong":
                reflected = 2.0 * n_dot_l[..., None] * normal - to_light
                cosine = dot(reflected, view_dir)
            else:
                cosine = dot(normal, safe_normalize(to_light + view_dir))
            lobe = jnp.where(n_dot_l > 0, safe_pow(cosine, material.shininess), 0.0)
            out = out + material.ks * lobe[..., None]
    return out


def _shadowed(radiance, visibility):
    """``radiance (..., 3)`` times a one-sample light's visibility ``(..., 1)`` (``None``: unshadowed)."""
    if visibility is None:
        return radiance
    with jax.named_scope("shadow"):
        return radiance * visibility


def _directional(light: DirectionalLight, surface: Surface, kd, material, effects, visibility=None):
    to_light = jnp.broadcast_to(safe_normalize(light.direction), surface.position.shape)
    return _shadowed(light.intensity * _reflected(surface.normal, surface.view_dir, to_light, kd, material,
                                                  effects), visibility)


def _point(light: PointLight, surface: Surface, kd, material, effects, visibility=None):
    offset = light.position - surface.position
    with jax.named_scope("attenuation"):
        distance = safe_norm(offset)
        c, l, q = light.attenuation[0], light.attenuation[1], light.attenuation[2]
        falloff = safe_divide(1.0, c + l * distance + q * distance * distance)
    reflected = _reflected(surface.normal, surface.view_dir, safe_normalize(offset), kd, material, effects)
    return _shadowed(light.intensity * falloff[..., None] * reflected, visibility)


def area_light_samples(light: AreaLight) -> tuple[Float[Array, "S 3"], Float[Array, ""]]:
    """The stratified grid of sample points ``(S, 3)``, ``S = samples_per_side**2``, and one cell's area."""
    u_axis, v_axis = area_light_axes(light.normal)
    n = light.samples_per_side
    offsets = (jnp.arange(n, dtype=light.center.dtype) + 0.5) / n - 0.5
    su, sv = jnp.meshgrid(offsets * light.size[0], offsets * light.size[1], indexing="ij")
    points = light.center + su.reshape(-1, 1) * u_axis + sv.reshape(-1, 1) * v_axis
    return points, light.size[0] * light.size[1] / (n * n)


def _area(light: AreaLight, surface: Surface, kd, material, effects, visibility=None):
    points, cell_area = area_light_samples(light)
    emitter_normal = safe_normalize(light.normal)
    offset = points - surface.position[..., None, :]  # (..., S, 3)
    to_light = safe_normalize(offset)
    with jax.named_scope("attenuation"):
        squared_distance = dot(offset, offset)
        cos_emit = positive_part(-dot(to_light, emitter_normal))
        weight = cell_area * safe_divide(cos_emit, squared_distance)  # (..., S)
    if visibility is not None:
        with jax.named_scope("shadow"):
            weight = weight * visibility  # per sample: soft shadow edges

    def expand(x):
        return x[..., None, :]

    reflected = _reflected(expand(surface.normal), expand(surface.view_dir), to_light, expand(kd), material,
                           effects)
    return light.intensity * jnp.sum(weight[..., None] * reflected, axis=-2)


_LIGHT_TERMS = {"directional": _directional, "point": _point, "area": _area}


def _light_visibility(surface: Surface, index: int | None, light, effects: Effects):
    """The visibility ``(..., S)`` of light ``index`` when ``effects.shadows``, else ``None``."""
    if not effects.shadows:
        return None
    if surface.visibility is None or index is None:
        raise ValueError("shade: effects.shadows is on but the surface carries no visibility for this light "
                         "(compute it with lightfit.shadows.with_visibility, and pass the light's index)")
    visibility = surface.visibility[index]
    samples = light.samples_per_side ** 2 if light.kind == "area" else 1
    if visibility.shape[-1] != samples:
        raise ValueError(f"shade: visibility of light {index} has {visibility.shape[-1]} samples, "
                         f"the {light.kind} light has {samples}")
    return visibility


def _light_radiance(light, surface: Surface, material: Material, effects: Effects,
                    index: int | None = None) -> Float[Array, "... 3"]:
    """Radiance ``(..., 3)`` that one light (with its intensity) reflects toward the camera at ``surface``;
    ``index`` is the light's place in the rig (which visibility to read when ``effects.shadows``)."""
    kd = material.kd * surface.albedo
    visibility = _light_visibility(surface, index, light, effects)
    with jax.named_scope(light.kind):
        return _LIGHT_TERMS[light.kind](light, surface, kd, material, effects, visibility)


def environment_response(surface: Surface, material: Material, effects: Effects, order: int
                         ) -> Float[Array, "... 3 n"]:
    """Radiance ``(..., 3, (order + 1)^2)`` toward the camera per unit SH coefficient (module docstring): the
    environment's image is ``sum_i response[..., c, i] * L[i, c]`` per channel ``c``."""
    kd = material.kd * surface.albedo
    dtype = surface.position.dtype
    with jax.named_scope("environment"):
        with jax.named_scope("diffuse"):
            response = kd[..., :, None] * (sh.basis(surface.normal, order)
                                           * sh.cosine_lobe(order, dtype))[..., None, :]
        if effects.specular:
            with jax.named_scope("specular"):
                n_dot_v = dot(surface.normal, surface.view_dir)
                mirror = 2.0 * n_dot_v[..., None] * surface.normal - surface.view_dir
                exponent = material.shininess if effects.specular_model == "phong" else material.shininess / 4
                lobe = sh.basis(mirror, order) * sh.phong_lobe(exponent, order)
                response = response + material.ks[:, None] * lobe[..., None, :]
    return response


def _environment_radiance(environment: SHLight, surface: Surface, material: Material,
                          effects: Effects) -> Float[Array, "... 3"]:
    """``sum_i response[..., c, i] L[i, c]`` (`environment_response`), contracted before the RGB factors."""
    order = environment.order
    coefficients = environment.coefficients
    kd = material.kd * surface.albedo
    with jax.named_scope("environment"):
        with jax.named_scope("diffuse"):
            lobe = sh.cosine_lobe(order, coefficients.dtype)[:, None] * coefficients
            out = kd * (sh.basis(surface.normal, order) @ lobe)
        if effects.specular:
            with jax.named_scope("specular"):
                n_dot_v = dot(surface.normal, surface.view_dir)
                mirror = 2.0 * n_dot_v[..., None] * surface.normal - surface.view_dir
                exponent = material.shininess if effects.specular_model == "phong" else material.shininess / 4
                lobe = sh.phong_lobe(exponent, order)[:, None] * coefficients
                out = out + material.ks * (sh.basis(mirror, order) @ lobe)
    return out


def _ambient_radiance(surface: Surface, rig: LightRig, material: Material) -> Float[Array, "... 3"]:
    with jax.named_scope("ambient"):
        return material.ka * rig.ambient.intensity * surface.albedo


def shade_surface(surface: Surface, rig: LightRig, material: Material,
                  effects: Effects) -> Float[Array, "... 3"]:
    """Outgoing linear radiance ``(..., 3)`` toward the camera at each point of ``surface``."""
    effects.check_rig(rig)
    radiance = jnp.zeros_like(surface.position)
    if effects.ambient:
        radiance = radiance + _ambient_radiance(surface, rig, material)
    for index, light in enumerate(rig.lights):
        radiance = radiance + _light_radiance(light, surface, material, effects, index)
    if effects.environment is not None:
        radiance = radiance + _environment_radiance(rig.environment, surface, material, effects)
    return radiance


def shade(gbuffer: GBuffer, rig: LightRig, material: Material, effects: Effects) -> Float[Array, "... 3"]:
    """Shade a G-buffer (image ``(H, W)`` or compacted ``(P,)``): linear radiance ``(..., 3)``, 0 on
    background.

    ``effects.shading == "pixel"`` lights every pixel's own point and normal (Phong shading);
    ``"vertex"`` lights the mesh vertices and interpolates their colors with the barycentrics (Gouraud).
    """
    return _on_gbuffer(gbuffer, lambda surface: shade_surface(surface, rig, material, effects), effects)


def shade_light(gbuffer: GBuffer, light, material: Material, effects: Effects, index: int | None = None
                ) -> Float[Array, "... 3"]:
    """The radiance ``(..., 3)`` of one light alone (with its own intensity) on a G-buffer, 0 on background.

    The shaded image is linear in every intensity: ``shade = ambient term + sum of shade_light`` over the
    rig's lights, which is what the fit's closed-form intensities and analytic Jacobian columns use. The
    ambient term is `shade_ambient`. ``effects.light_kinds`` is not checked here (one light of any kind).
    ``index``: the light's place in the rig, needed when ``effects.shadows`` (its visibility is read from
    ``gbuffer``'s surface).
    """
    return _on_gbuffer(gbuffer, lambda surface: _light_radiance(light, surface, material, effects, index),
                       effects)


def shade_ambient(gbuffer: GBuffer, ambient, material: Material, effects: Effects) -> Float[Array, "... 3"]:
    """The ambient term ``ka * albedo * Ia`` ``(..., 3)`` on a G-buffer (zeros when ``effects.ambient`` is
    off, so a scene without ambient light traces none), 0 on background."""
    if not effects.ambient:
        return jnp.zeros_like(gbuffer.surface.position)
    rig = LightRig((), ambient)
    return _on_gbuffer(gbuffer, lambda surface: _ambient_radiance(surface, rig, material), effects)


def shade_environment(gbuffer: GBuffer, environment: SHLight, material: Material,
                      effects: Effects) -> Float[Array, "... 3"]:
    """The radiance ``(..., 3)`` of an SH environment alone on a G-buffer, 0 on background (``effects`` gives
    the specular term and model; its ``environment`` field is not checked)."""
    def shade_points(surface):
        return _environment_radiance(environment, surface, material, effects)

    return _on_gbuffer(gbuffer, shade_points, effects)


def environment_basis(gbuffer: GBuffer, material: Material, effects: Effects, order: int
                      ) -> Float[Array, "... 3 n"]:
    """Per unit SH coefficient, the image ``(..., 3, (order + 1)^2)`` on a G-buffer (0 on background): the
    columns of the closed-form solve and of the Jacobian (the image is linear in the coefficients)."""
    n = sh.num_coefficients(order)

    def flat(surface):
        response = environment_response(surface, material, effects, order)
        return response.reshape(response.shape[:-2] + (3 * n,))

    images = _on_gbuffer(gbuffer, flat, effects)
    return images.reshape(images.shape[:-1] + (3, n))


def _on_gbuffer(gbuffer: GBuffer, shade_points, effects: Effects) -> Float[Array, "... 3"]:
    if effects.shading == "pixel":
        radiance = shade_points(gbuffer.surface)
    else:
        vertex_radiance = shade_points(gbuffer.vertex_surface)
        radiance = jnp.einsum("...k,...kc->...c", gbuffer.barycentrics, vertex_radiance[gbuffer.vertex_ids])
    return jnp.where(gbuffer.mask[..., None], radiance, 0.0)
