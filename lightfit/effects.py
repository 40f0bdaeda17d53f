"""`Effects`: the static description of which shading terms a scene calls for.

The shader branches on an `Effects` in plain Python, so a term that a scene does not call for is never traced:
a diffuse-only scene's program has no specular ``pow``/``log``, a scene without point or area lights has no
distance fall-off, a scene without a texture samples none (the texture is read once, by the rasterizer).
`Effects` is hashable and is passed to ``jit`` as a static argument; new light *values* never recompile.

Each traced term sits in a ``jax.named_scope`` named after it (see `TERM_SCOPES`), so tests and benchmarks
can read off a jaxpr exactly which terms were traced (`traced_terms`).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import equinox as eqx
import jax.extend.core
import numpy as np

from lightfit.scene import LIGHT_KINDS, InvalidSceneError, LightRig, Scene
from lightfit.shadows import needs_shadows

ShadingMode = Literal["pixel", "vertex"]
SpecularModel = Literal["phong", "blinn"]
AlbedoSource = Literal["constant", "vertex", "texture"]

#: The named scopes the shader opens, one per term.
TERM_SCOPES = ("ambient", "directional", "point", "area", "environment", "diffuse", "specular", "attenuation",
               "shadow")


@dataclasses.dataclass(frozen=True)
class Effects:
    """Which terms to simulate. Derive it from a scene with `Effects.of`; every field is plain Python data.

    Attributes:
        light_kinds: kinds of the scene's lights in order, e.g. ``("directional", "point")``.
        ambient: trace the ambient term ``ka * Ia``.
        specular: trace the specular term (the material has ``ks > 0``, or ``ks`` is fitted).
        specular_model: ``"phong"`` (``(R.V)^n``, the default) or ``"blinn"`` (``(N.H)^n``).
        shading: ``"pixel"`` (Phong shading, the default) or ``"vertex"`` (Gouraud: light the vertices,
            interpolate the color).
        albedo: where the per-point albedo multiplier comes from (``"constant"``, ``"vertex"``,
            ``"texture"``).
        shadows: trace cast shadows (each light's term times its per-pixel, per-sample visibility, carried
            by the surface: `lightfit.shadows`). `Effects.of` turns it on for a non-convex mesh or several
            objects (`lightfit.shadows.needs_shadows`); convex scenes keep a program without it.
        environment: the SH order (0, 1 or 2) of the rig's environment (`lightfit.scene.SHLight`), or
            ``None``: no environment term is traced.
    """

    light_kinds: tuple[str, ...] = ()
    ambient: bool = True
    specular: bool = False
    specular_model: SpecularModel = "phong"
    shading: ShadingMode = "pixel"
    albedo: AlbedoSource = "constant"
    shadows: bool = False
    environment: int | None = None

    def __post_init__(self):
        if self.environment is not None and self.environment not in (0, 1, 2):
            raise InvalidSceneError(f"effects.environment: expected an SH order 0, 1 or 2 or None, got "
                                    f"{self.environment!r}")
        for kind in self.light_kinds:
            if kind not in LIGHT_KINDS:
                raise InvalidSceneError(f"effects.light_kinds: unknown light kind {kind!r}; "
                                        f"expected one of {sorted(LIGHT_KINDS)}")
        if self.specular_model not in ("phong", "blinn"):
            raise InvalidSceneError(
                f"effects.specular_model: expected 'phong' or 'blinn', got {self.specular_model!r}"
            )
        if self.shading not in ("pixel", "vertex"):
            raise InvalidSceneError(f"effects.shading: expected 'pixel' or 'vertex', got {self.shading!r}")
        if self.albedo not in ("constant", "vertex", "texture"):
            raise InvalidSceneError(f"effects.albedo: expected constant|vertex|texture, got {self.albedo!r}")

    @property
    def attenuation(self) -> bool:
        """Whether any light has distance fall-off (point and area lights do)."""
        return any(kind in ("point", "area") for kind in self.light_kinds)

    @classmethod
    def of(cls, scene: Scene, *, shading: ShadingMode = "pixel", specular_model: SpecularModel = "phong",
           specular: bool | None = None, shadows: bool | None = None) -> Effects:
        """The effects ``scene`` calls for. Reads concrete values, so call it outside ``jit``.

        ``specular`` overrides the detection from ``ks`` (a fit that frees ``ks`` needs the term traced).
        Ambient is traced when ``ka * Ia`` is not identically zero. ``shadows`` overrides the detection
        from the mesh (`shadows_for`).
        """
        return cls.of_lighting(scene.rig, scene.material, albedo=scene.mesh.albedo_source, shading=shading,
                               specular_model=specular_model, specular=specular,
                               shadows=shadows_for(scene.mesh, shadows))

    @classmethod
    def of_lighting(cls, rig: LightRig, material, *, albedo: str = "constant", shading: ShadingMode = "pixel",
                    specular_model: SpecularModel = "phong", specular: bool | None = None,
                    shadows: bool = False) -> Effects:
        """`of` for a rig and material on geometry whose albedo comes from ``albedo`` (``"constant"``,
        ``"vertex"`` or ``"texture"``): geometry without a mesh, such as a normal map (which casts no
        shadows it could compute: ``shadows`` is then False)."""
        if specular is None:
            specular = bool(np.any(np.asarray(material.ks) > 0))
        ambient = bool(np.any(np.asarray(material.ka) * np.asarray(rig.ambient.intensity) != 0))
        return cls(light_kinds=rig.kinds, ambient=ambient, specular=specular,
                   specular_model=specular_model, shading=shading, albedo=albedo, shadows=bool(shadows),
                   environment=rig.environment_order)

    def check_rig(self, rig: LightRig) -> None:
        """Raise a clear error when a rig does not have the light kinds this `Effects` was made for."""
        kinds = rig.kinds
        if kinds != self.light_kinds:
            raise InvalidSceneError(f"lights: effects were derived for {self.light_kinds} but got {kinds}; "
                                    "derive them again with Effects.of(scene)")
        if rig.environment_order != self.environment:
            raise InvalidSceneError(f"environment: effects were derived for SH order {self.environment} but "
                                    f"the rig's is {rig.environment_order}; derive them again with "
                                    "Effects.of(scene)")


def shadows_for(mesh, shadows: bool | None = None) -> bool:
    """``shadows`` when given (forced on or off), else whether ``mesh`` can shadow itself (non-convex or
    several objects: `lightfit.shadows.needs_shadows`, host NumPy). The one place the default is derived."""
    if shadows is not None:
        return bool(shadows)
    return needs_shadows(mesh)[0]


def traced_terms(fn, *args, **kwargs) -> set[str]:
    """The shading terms (`TERM_SCOPES`) whose named scopes occur in the jaxpr of ``fn(*args, **kwargs)``.

    Arrays in the arguments are traced; everything else (an `Effects`, ints, strings) is static, so
    ``traced_terms(shade, gbuffer, rig, material, effects)`` works as written.
    """
    closed, _, _ = eqx.filter_make_jaxpr(fn)(*args, **kwargs)
    found: set[str] = set()

    def visit(jaxpr):
        for eqn in jaxpr.eqns:
            stack = str(eqn.source_info.name_stack)
            found.update(term for term in TERM_SCOPES if term in stack.split("/"))
            for sub in _subjaxprs(eqn):
                visit(sub)

    visit(closed.jaxpr)
    return found


def traced_primitives(fn, *args, **kwargs) -> set[str]:
    """Names of all primitives in the jaxpr of ``fn(*args, **kwargs)``, sub-jaxprs included (non-array
    arguments are static, as in `traced_terms`)."""
    closed, _, _ = eqx.filter_make_jaxpr(fn)(*args, **kwargs)
    found: set[str] = set()

    def visit(jaxpr):
        for eqn in jaxpr.eqns:
            found.add(eqn.primitive.name)
            for sub in _subjaxprs(eqn):
                visit(sub)

    visit(closed.jaxpr)
    return found


def _subjaxprs(eqn):
    return jax.extend.core.jaxprs_in_params(eqn.params)
