"""Peers side by side: the same fit done the way other tools would do it, timed pair by pair in one run.

    python benchmarks/peers.py              # full: captures dir1 and dir_point at 128^2 (512^2 on a GPU)
    python benchmarks/peers.py --quick      # dir1 at 64^2, a short Adam grid, small renders
    python benchmarks/peers.py --only scipy,optax --size 256 --out DIR

Fitting peers all start from the same point -- lightfit's best closed-form start (``n_starts=1``) -- on the
same compacted G-buffer pixels with the same noise-model weights, and are compared at **equal accuracy**:

* the yardstick is one float64 NumPy cost ``0.5 * sum(whitened residual^2)`` evaluated on every method's
  parameters; ``C_ref`` is the lowest final cost any method reached, and a method has *reached* the
  accuracy once its cost is within ``--delta-chi2`` (default 0.01) of it in chi-square, i.e. its parameters
  are within about 0.1 standard errors of the optimum;
* ``lightfit-lm``: `lightfit.engine.solve_starts` (optimistix Levenberg–Marquardt, forward-mode Jacobian,
  Jacobi-scaled), one start, steady-state time to convergence (an upper bound of its time to reach);
* ``scipy-lm`` / ``scipy-trf``: `scipy.optimize.least_squares` (MINPACK LM / trust-region reflective,
  ``x_scale='jac'``) on a NumPy implementation of the same shader (directional/point + ambient + Phong) with
  a forward-difference Jacobian; same parameterization (tangent-plane directions, log intensities,
  ``log(n - 1)``, positions in scene radii). The time to reach is read off a log of every trial point;
* ``optax-adam``: first-order fitting as differentiable renderers do it: Adam on the same JAX residual
  (`lightfit.problem.residuals`, unscaled local parameters), a small learning-rate grid, in jitted chunks;
  the time and steps to reach the accuracy, or the error reached within 10x lightfit's LM time.

``ratio`` = peer time / lightfit-lm time, measured in the same process one right after the other.

Forward rendering peer (``--only opengl``): OpenGL through moderngl (EGL, standalone; Mesa llvmpipe on a CPU
box, the GPU's driver on a GPU box) running the same Phong shader in GLSL with the same OpenCV camera, against
`lightfit.rasterize` + `lightfit.render_gbuffer`; frame times and the difference of the two images on pixels
both cover (an independent check of the forward model).

Outputs in ``--out`` (default benchmarks/results), tagged with the device: ``peers_<tag>.csv`` (fitting),
``peers_opengl_<tag>.csv`` (rendering) and ``peers_<tag>.md``. Parts whose package is missing (scipy, optax,
moderngl) are skipped with a printed note. Benchmarks measure; they never assert a time.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import traceback
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common as C  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import lightfit  # noqa: E402
from lightfit.engine import solve_starts  # noqa: E402
from lightfit.problem import residuals  # noqa: E402
from lightfit.scene import DirectionalLight, LightRig, Material, PointLight  # noqa: E402

PARTS = ("scipy", "optax", "opengl")


# ------------------------------------------------------------------------------- the NumPy shader peer


class NumpyModel:
    """The Phong shader of `lightfit.shading` (directional and point lights, ambient, Phong or no specular)
    in float64 NumPy on the compacted G-buffer arrays of a `lightfit.Problem`, with the same
    parameterization as `lightfit.Parameterization` anchored at ``rig``/``material`` (column scale 1). Only
    the problem's real pixels (``problem.valid``), not its bucket's padding rows."""

    def __init__(self, problem, free, rig: LightRig, material: Material):
        surface = problem.gbuffer.surface
        valid = np.asarray(problem.valid)

        def f64(x):
            return np.asarray(x, np.float64)

        def pixels(x):
            return f64(x)[valid]

        self.position, self.normal = pixels(surface.position), pixels(surface.normal)
        self.view, self.albedo = pixels(surface.view_dir), pixels(surface.albedo)
        self.observed, self.weights = pixels(problem.observed), pixels(problem.weights)
        self.exposure = float(problem.exposure)
        self.length_scale = float(problem.length_scale)
        self.specular = problem.effects.specular
        if problem.effects.specular_model != "phong" or problem.effects.shading != "pixel":
            raise ValueError("the NumPy peer implements per-pixel Phong only")
        self.free = free
        self.ka, self.kd, self.ks = f64(material.ka), f64(material.kd), f64(material.ks)
        self.n0 = float(material.shininess)
        self.ambient0 = f64(rig.ambient.intensity)
        self.lights0 = []
        for light in rig.lights:
            if isinstance(light, DirectionalLight):
                d = f64(light.direction) / np.linalg.norm(f64(light.direction))
                helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
                e1 = helper - helper @ d * d
                e1 /= np.linalg.norm(e1)
                self.lights0.append(
                    ("directional", d, np.stack([e1, np.cross(d, e1)]), f64(light.intensity), None)
                )
            elif isinstance(light, PointLight):
                self.lights0.append(
                    ("point", f64(light.position), None, f64(light.intensity), f64(light.attenuation))
                )
            else:
                raise ValueError("the NumPy peer implements directional and point lights only")
        self.size = free.size

    def unpack(self, x: np.ndarray):
        """``x`` -> (lights [(kind, direction or position, intensity, attenuation)], ambient, shininess)."""
        k = 0
        lights = []
        for kind, geometry, basis, intensity, attenuation in self.lights0:
            if kind == "directional":
                d = geometry + x[k:k + 2] @ basis
                geometry_x = d / np.linalg.norm(d)
                k += 2
            else:
                geometry_x = geometry + self.length_scale * x[k:k + 3]
                k += 3
            lights.append((kind, geometry_x, intensity * np.exp(x[k:k + 3]), attenuation))
            k += 3
        ambient = self.ambient0 * np.exp(x[k:k + 3])
        k += 3
        n = 1.0 + (self.n0 - 1.0) * math.exp(x[k]) if self.free.shininess else self.n0
        return lights, ambient, n

    def radiance(self, x: np.ndarray) -> np.ndarray:
        lights, ambient, n = self.unpack(x)
        kd = self.kd * self.albedo
        out = self.ka * ambient * self.albedo
        N, V = self.normal, self.view
        for kind, geometry, intensity, attenuation in lights:
            if kind == "directional":
                L = np.broadcast_to(geometry, N.shape)
                falloff = 1.0
            else:
                offset = geometry - self.position
                distance = np.linalg.norm(offset, axis=1)
                L = offset / distance[:, None]
                c, l, q = attenuation
                falloff = (1.0 / (c + l * distance + q * distance * distance))[:, None]
            ndl = np.einsum("pi,pi->p", N, L)
            reflected = kd * np.maximum(ndl, 0.0)[:, None]
            if self.specular:
                R = 2.0 * ndl[:, None] * N - L
                cosine = np.einsum("pi,pi->p", R, V)
                lobe = np.where((ndl > 0) & (cosine > 1e-30), np.power(np.maximum(cosine, 1e-30), n), 0.0)
                reflected = reflected + self.ks * lobe[:, None]
            out = out + intensity * falloff * reflected
        return out

    def residuals(self, x: np.ndarray) -> np.ndarray:
        return (self.weights * (self.exposure * self.radiance(x) - self.observed)).reshape(-1)

    def cost(self, x: np.ndarray) -> float:
        r = self.residuals(x)
        return 0.5 * float(r @ r)

    def x_of(self, rig: LightRig, material: Material) -> np.ndarray:
        """Local parameters of a rig/material (the inverse of `unpack`, directions projected on the
        tangent plane)."""
        x = []
        for (kind, geometry, basis, intensity, _), light in zip(self.lights0, rig.lights, strict=True):
            if kind == "directional":
                d = np.asarray(light.direction, np.float64)
                d = d / np.linalg.norm(d)
                # normalize(d0 + a e1 + b e2) = d  <=>  (a, b) = (d . e) / (d . d0)
                x.extend(basis @ d / (d @ geometry))
            else:
                x.extend((np.asarray(light.position, np.float64) - geometry) / self.length_scale)
            x.extend(np.log(np.asarray(light.intensity, np.float64) / intensity))
        x.extend(np.log(np.asarray(rig.ambient.intensity, np.float64) / self.ambient0))
        if self.free.shininess:
            x.append(math.log((float(material.shininess) - 1.0) / (self.n0 - 1.0)))
        return np.asarray(x)


def forward_difference_jacobian(fun, x: np.ndarray, f0: np.ndarray) -> np.ndarray:
    """scipy's '2-point' rule: step ``sqrt(eps) * max(1, |x|)``, one evaluation per parameter."""
    eps = np.finfo(np.float64).eps ** 0.5
    jac = np.empty((f0.size, x.size))
    for i in range(x.size):
        h = eps * max(1.0, abs(x[i]))
        step = x.copy()
        step[i] += h
        jac[:, i] = (fun(step) - f0) / h
    return jac


# ------------------------------------------------------------------------------------------ fitting


class Recorder:
    """Wraps the residual: logs (time since start, cost) of every trial point the solver evaluates."""

    def __init__(self, model: NumpyModel):
        self.model = model
        self.start = time.perf_counter()
        self.log: list[tuple[float, float]] = []
        self._last = None

    def fun(self, x):
        r = self.model.residuals(x)
        self.log.append((time.perf_counter() - self.start, 0.5 * float(r @ r)))
        self._last = (x.copy(), r)
        return r

    def jac(self, x):
        f0 = (
            self._last[1]
            if self._last is not None and np.array_equal(self._last[0], x)
            else self.model.residuals(x)
        )
        return forward_difference_jacobian(self.model.residuals, x, f0)

    def time_to(self, threshold: float) -> float | None:
        for t, cost in self.log:
            if cost <= threshold:
                return t
        return None


def run_scipy(model: NumpyModel, method: str, repeats: int):
    from scipy.optimize import least_squares

    runs = []
    for _ in range(max(repeats, 1)):
        recorder = Recorder(model)
        start = time.perf_counter()
        solution = least_squares(recorder.fun, np.zeros(model.size), jac=recorder.jac, method=method,
                                 x_scale="jac")
        runs.append((time.perf_counter() - start, recorder, solution))
    runs.sort(key=lambda run: run[0])
    return runs[len(runs) // 2]  # the median run, with its own log of trial points


def adam_runner(problem, param, chunk: int):
    """A jitted chunk of ``chunk`` Adam steps with the learning rate as a traced hyperparameter."""
    import optax

    args = (problem, param, None, 3.0)

    def loss(theta):
        r = residuals(theta, args)
        return 0.5 * jnp.sum(r * r)

    optimizer = optax.inject_hyperparams(optax.adam)(learning_rate=1e-2)

    @jax.jit
    def run_chunk(theta, state):
        def body(carry, _):
            theta, state = carry
            value, grad = jax.value_and_grad(loss)(theta)
            updates, state = optimizer.update(grad, state, theta)
            return (optax.apply_updates(theta, updates), state), value

        (theta, state), values = jax.lax.scan(body, (theta, state), None, length=chunk)
        return theta, state, values

    def init(lr):
        state = optimizer.init(param.zeros())
        state.hyperparams["learning_rate"] = jnp.asarray(lr, param.zeros().dtype)
        return state

    return run_chunk, init


def run_adam(problem, param, model: NumpyModel, lr: float, threshold: float, budget_s: float, max_steps: int,
             chunk: int, runner):
    """Adam from ``param``'s anchor: (steps to reach, time to reach, final x, total steps, time, costs)."""
    run_chunk, init = runner
    theta, state = param.zeros(), init(lr)
    elapsed, steps, reached_steps, reached_time = 0.0, 0, None, None
    x = np.zeros(model.size)
    while elapsed < budget_s and steps < max_steps:
        start = time.perf_counter()
        theta, state, _ = run_chunk(theta, state)
        theta.block_until_ready()
        elapsed += time.perf_counter() - start
        steps += chunk
        x = model.x_of(*param.unpack(theta))
        if not np.all(np.isfinite(x)):
            break
        if reached_steps is None and model.cost(x) <= threshold:
            reached_steps, reached_time = steps, elapsed
            break
    return reached_steps, reached_time, x, steps, elapsed


def fit_peers(args, parts, machine) -> list[dict]:
    rows: list[dict] = []
    scipy = C.optional("scipy.optimize") if "scipy" in parts else None
    optax = C.optional("optax") if "optax" in parts else None
    if "scipy" in parts and scipy is None:
        C.note("scipy not installed: scipy.optimize.least_squares peers skipped")
    if "optax" in parts and optax is None:
        C.note("optax not installed: Adam peer skipped")
    for name in args.captures:
        capture = C.build_capture(name, args.size, source=args.source)
        effects = C.effects_for(capture)
        free = C.free_for(effects)
        problem = C.build(capture, effects)
        crb = C.crb_at_truth(capture, problem, free)
        options = lightfit.FitOptions(n_starts=1)
        (start_rig, start_material), = C.fit_starts(problem, free, options, capture.guess,
                                                    templates=capture.rig.lights)
        param = lightfit.Parameterization.anchored(start_rig, start_material, free, problem.length_scale)
        start_rig, start_material = param.unpack(param.zeros())  # floored / normalized, as every peer sees it
        model = NumpyModel(problem, free, start_rig, start_material)
        jax_r0 = np.asarray(residuals(param.zeros(), (problem, param, None, 3.0)), np.float64)
        jax_r0 = jax_r0.reshape(-1, 3)[np.asarray(problem.valid)].reshape(-1)  # the real pixels
        shader_check = float(np.max(np.abs(model.residuals(np.zeros(model.size)) - jax_r0)))
        start_cost = model.cost(np.zeros(model.size))
        C.log(
            f"[{name}] {problem.num_used} px (bucket {problem.num_pixels}), {free.size} parameters; "
            "NumPy vs JAX residual at the start: "
            f"max |diff| {shader_check:.2e} (whitened units); start cost {start_cost:.6g}"
        )

        def record(method, x_or_rig, time_s, **extra):
            rig, material = x_or_rig if isinstance(x_or_rig, tuple) else (None, None)
            x = model.x_of(rig, material) if rig is not None else x_or_rig  # noqa: B023 - called in this iteration
            row = {"capture": name, "source": capture.source, "pixels": problem.num_used,  # noqa: B023 - called in this iteration
                   "bucket": problem.num_pixels, "method": method,  # noqa: B023 - called in this iteration
                   "time_s": time_s, "final_cost": model.cost(x), **extra}  # noqa: B023 - called in this iteration
            row["_x"] = x
            rows.append(row)
            return row

        # lightfit LM, one start (compile first, then steady-state)
        anchors = C.stack([param])
        timing, out = C.time_call(lambda: solve_starts(problem, anchors, options), args.repeats)  # noqa: B023 - called in this iteration
        rig, material, status, _, steps = C.best_solution(out)
        lm_row = record(
            "lightfit-lm",
            (rig, material),
            timing.median_s,
            steps=steps,
            compile_s=timing.compile_s,
            status=lightfit.result.status_text(status)[0],
            note="time to convergence (upper bound)",
        )
        lm_time = timing.median_s
        peer_rows = [lm_row]

        if scipy is not None:
            for method in ("lm", "trf"):
                time_s, recorder, solution = run_scipy(model, method, args.repeats)
                row = record(f"scipy-{method}", solution.x, time_s, steps=int(solution.nfev),
                             status=solution.message[:60], recorder=recorder)
                peer_rows.append(row)

        c_ref = min(row["final_cost"] for row in peer_rows)
        threshold = c_ref + 0.5 * args.delta_chi2
        if optax is not None:
            chunk = args.chunk
            runner = adam_runner(problem, param, chunk)
            run_chunk, init = runner
            start = time.perf_counter()
            block = run_chunk(param.zeros(), init(1e-2))
            jax.block_until_ready(block)
            adam_compile = time.perf_counter() - start
            budget = args.adam_budget * lm_time
            best = None
            for lr in args.lrs:
                reached_steps, reached_time, x, steps, elapsed = run_adam(
                    problem, param, model, lr, threshold, budget, args.adam_max_steps, chunk, runner)
                row = record("optax-adam", x, elapsed, steps=steps, lr=lr, compile_s=adam_compile,
                             reached_steps=reached_steps, time_to_reach_s=reached_time,
                             note=f"budget {args.adam_budget:g}x LM time = {budget:.3g}s, chunks of {chunk}")
                C.log(
                    f"  adam lr={lr:g}: "
                    + (
                        f"reached in {reached_steps} steps, {reached_time:.3g}s"
                        if reached_steps
                        else f"not reached in {steps} steps / {elapsed:.3g}s; "
                        f"delta chi2 {2 * (row['final_cost'] - c_ref):.3g}"
                    )
                )
                key = (reached_time if reached_time is not None else math.inf, row["final_cost"])
                if best is None or key < best[0]:
                    best = (key, row)
            if best is not None:
                best[1]["best_lr"] = True

        # accuracy, time to reach, ratios
        for row in [r for r in rows if r["capture"] == name]:
            x = row.pop("_x")
            recorder = row.pop("recorder", None)
            row["c_ref"] = c_ref
            row["delta_chi2"] = 2.0 * (row["final_cost"] - c_ref)
            row["reached"] = row["final_cost"] <= threshold
            if row["method"] == "lightfit-lm":
                row["time_to_reach_s"] = row["time_s"] if row["reached"] else None
            elif recorder is not None:
                row["time_to_reach_s"] = recorder.time_to(threshold)
            ttr = row.get("time_to_reach_s")
            row["ratio_time_to_reach"] = ttr / lm_time if ttr is not None else None
            row["ratio_time"] = row["time_s"] / lm_time
            lights, ambient, n = model.unpack(x)
            fitted_rig = _rig_from(lights, ambient, capture.rig)
            fitted_material = Material(ka=capture.material.ka, kd=capture.material.kd, ks=capture.material.ks,
                                       shininess=n)
            row.update(
                C.accuracy(fitted_rig, fitted_material, capture.rig, capture.material, capture.center, crb)
            )
            row["shader_check"] = shader_check
            row["start_delta_chi2"] = 2.0 * (start_cost - c_ref)
            if row["method"] == "lightfit-lm":
                C.log(f"  start: delta chi2 {row['start_delta_chi2']:.4g} above the best")
            C.log(f"  {row['method']:12s} {'lr=' + C.fmt(row.get('lr')) if row.get('lr') else '':10s} "
                  f"time {row['time_s']:.3g}s  reach {C.fmt(row.get('time_to_reach_s')) or '-':>7s}s  "
                  f"x{C.fmt(row.get('ratio_time_to_reach')) or '-':>6s}  dchi2 {row['delta_chi2']:.3g}  "
                  f"dir {row['dir_err_deg']:.3g} deg")
    return rows


def _rig_from(lights, ambient, template: LightRig) -> LightRig:
    out = []
    for (kind, geometry, intensity, _), light in zip(lights, template.lights, strict=True):
        if kind == "directional":
            out.append(DirectionalLight(direction=geometry, intensity=intensity))
        else:
            out.append(PointLight(position=geometry, intensity=intensity, attenuation=light.attenuation))
    return LightRig(out, lightfit.AmbientLight(ambient))


# ------------------------------------------------------------------------------------------- OpenGL

VERTEX_SHADER = """
#version 330
uniform mat4 u_world_to_clip;
in vec3 in_position;
in vec3 in_normal;
out vec3 v_position;
out vec3 v_normal;
void main() {
    v_position = in_position;
    v_normal = in_normal;
    gl_Position = u_world_to_clip * vec4(in_position, 1.0);
}
"""

FRAGMENT_SHADER = """
#version 330
const int MAX_LIGHTS = 4;
uniform vec3 u_camera_center;
uniform vec3 u_ka; uniform vec3 u_kd; uniform vec3 u_ks; uniform float u_shininess;
uniform vec3 u_ambient;
uniform int u_count;
uniform int u_kind[MAX_LIGHTS];          // 0 directional, 1 point
uniform vec3 u_geometry[MAX_LIGHTS];     // direction toward the light, or position
uniform vec3 u_intensity[MAX_LIGHTS];
uniform vec3 u_attenuation[MAX_LIGHTS];
uniform float u_exposure;
uniform int u_specular;
in vec3 v_position;
in vec3 v_normal;
out vec4 color;
void main() {
    vec3 N = normalize(v_normal);
    vec3 V = normalize(u_camera_center - v_position);
    vec3 radiance = u_ka * u_ambient;
    for (int i = 0; i < u_count; ++i) {
        vec3 L; float falloff = 1.0;
        if (u_kind[i] == 0) { L = normalize(u_geometry[i]); }
        else {
            vec3 offset = u_geometry[i] - v_position;
            float d = length(offset);
            L = offset / d;
            falloff = 1.0 / (u_attenuation[i].x + u_attenuation[i].y * d + u_attenuation[i].z * d * d);
        }
        float ndl = dot(N, L);
        vec3 reflected = u_kd * max(ndl, 0.0);
        if (u_specular != 0 && ndl > 0.0) {
            vec3 R = 2.0 * ndl * N - L;
            float c = dot(R, V);
            if (c > 1e-30) reflected += u_ks * exp(u_shininess * log(c));
        }
        radiance += u_intensity[i] * falloff * reflected;
    }
    color = vec4(clamp(u_exposure * radiance, 0.0, 1.0), 1.0);
}
"""


def gl_context(moderngl):
    """An offscreen context: EGL first (headless), then the default standalone backend."""
    errors = []
    for kwargs in ({"backend": "egl"}, {}):
        try:
            return moderngl.create_context(standalone=True, require=330, **kwargs), kwargs.get(
                "backend", "default"
            )
        except Exception as error:
            errors.append(f"{kwargs or 'default'}: {error}")
    raise RuntimeError("; ".join(errors))


def opencv_to_clip(camera, near: float, far: float) -> np.ndarray:
    """World -> OpenGL clip matrix for an OpenCV camera, so that pixel (u, v) of the OpenCV image (centers at
    integers, v down) is GL window pixel (u, H - 1 - v) (centers at half-integers, y up)."""
    K = np.asarray(camera.K, np.float64)
    W, H = camera.width, camera.height
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    projection = np.array([
        [2 * fx / W, 2 * s / W, (2 * cx + 1) / W - 1, 0],
        [0, -2 * fy / H, 1 - (2 * cy + 1) / H, 0],
        [0, 0, (far + near) / (far - near), -2 * far * near / (far - near)],
        [0, 0, 1, 0]])
    view = np.eye(4)
    view[:3, :3] = np.asarray(camera.R, np.float64)
    view[:3, 3] = np.asarray(camera.t, np.float64)
    return projection @ view


class GLRenderer:
    def __init__(self, moderngl, ctx, mesh, material, rig, exposure: float, specular: bool):
        self.ctx = ctx
        self.moderngl = moderngl
        self.program = ctx.program(vertex_shader=VERTEX_SHADER, fragment_shader=FRAGMENT_SHADER)
        vertices = np.asarray(mesh.vertices, np.float32)
        normals = np.asarray(mesh.vertex_normals, np.float32)
        data = np.concatenate([vertices, normals], axis=1).astype("f4")
        self.vbo = ctx.buffer(data.tobytes())
        self.ibo = ctx.buffer(np.asarray(mesh.faces, np.int32).astype("i4").tobytes())
        self.vao = ctx.vertex_array(self.program, [(self.vbo, "3f 3f", "in_position", "in_normal")],
                                    index_buffer=self.ibo, index_element_size=4)
        p = self.program
        p["u_ka"].value = tuple(np.asarray(material.ka, float))
        p["u_kd"].value = tuple(np.asarray(material.kd, float))
        p["u_ks"].value = tuple(np.asarray(material.ks, float))
        p["u_shininess"].value = float(material.shininess)
        p["u_ambient"].value = tuple(np.asarray(rig.ambient.intensity, float))
        p["u_exposure"].value = float(exposure)
        p["u_specular"].value = int(specular)
        p["u_count"].value = len(rig.lights)
        kinds, geometry, intensity, attenuation = [], [], [], []
        for light in rig.lights:
            if isinstance(light, DirectionalLight):
                kinds.append(0)
                geometry.append(tuple(np.asarray(light.direction, float)))
                attenuation.append((1.0, 0.0, 0.0))
            elif isinstance(light, PointLight):
                kinds.append(1)
                geometry.append(tuple(np.asarray(light.position, float)))
                attenuation.append(tuple(np.asarray(light.attenuation, float)))
            else:
                raise ValueError("the GLSL peer renders directional and point lights only")
            intensity.append(tuple(np.asarray(light.intensity, float)))
        pad = 4 - len(kinds)
        p["u_kind"].value = kinds + [0] * pad
        p["u_geometry"].value = geometry + [(0.0, 0.0, 1.0)] * pad
        p["u_intensity"].value = intensity + [(0.0, 0.0, 0.0)] * pad
        p["u_attenuation"].value = attenuation + [(1.0, 0.0, 0.0)] * pad
        self.fbo = None
        self.size = None

    def set_camera(self, camera, near: float, far: float):
        if self.size != (camera.width, camera.height):
            if self.fbo is not None:
                self.fbo.release()
            color = self.ctx.renderbuffer((camera.width, camera.height), components=4, dtype="f4")
            depth = self.ctx.depth_renderbuffer((camera.width, camera.height))
            self.fbo = self.ctx.framebuffer(color_attachments=[color], depth_attachment=depth)
            self.size = (camera.width, camera.height)
        matrix = opencv_to_clip(camera, near, far)
        self.program["u_world_to_clip"].write(matrix.T.astype("f4").tobytes())  # column-major
        self.program["u_camera_center"].value = tuple(np.asarray(camera.center, float))

    def draw(self):
        self.fbo.use()
        self.ctx.enable(self.moderngl.DEPTH_TEST)
        self.ctx.disable(self.moderngl.CULL_FACE)
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self.vao.render(self.moderngl.TRIANGLES)
        self.ctx.finish()

    def read(self) -> np.ndarray:
        width, height = self.size
        data = np.frombuffer(self.fbo.read(components=4, dtype="f4"), np.float32).reshape(height, width, 4)
        return data[::-1]  # GL rows start at the bottom


def opengl_peer(args, machine) -> tuple[list[dict], str]:
    moderngl = C.optional("moderngl")
    if moderngl is None:
        C.note("moderngl not installed (pip install moderngl): OpenGL peer skipped")
        return [], "moderngl not installed"
    try:
        ctx, backend = gl_context(moderngl)
    except Exception as error:
        C.note(f"no OpenGL context ({error}); OpenGL peer skipped")
        return [], f"no context: {error}"
    renderer_name, version = ctx.info.get("GL_RENDERER"), ctx.info.get("GL_VERSION")
    info = f"{renderer_name} / {version} via moderngl {moderngl.__version__} ({backend})"
    C.log(f"OpenGL: {info}")
    rows = []
    for name in args.gl_captures:
        base = C.build_capture(name, 32, source=args.source)
        effects = C.effects_for(base)
        renderer = GLRenderer(moderngl, ctx, base.mesh, base.material, base.rig, float(base.sensor.exposure),
                              effects.specular)
        linear = lightfit.Sensor(base.sensor.exposure, srgb=False)
        for size in args.gl_sizes:
            camera = _resized(base.cameras[0], size)
            distance = float(np.linalg.norm(np.asarray(camera.center) - base.center))
            radius = float(np.max(np.linalg.norm(np.asarray(base.mesh.vertices) - base.center, axis=1)))
            near, far = max(distance - 2 * radius, 1e-3), distance + 2 * radius
            try:
                renderer.set_camera(camera, near, far)
                gl_draw, _ = C.time_call(renderer.draw, args.repeats)
                gl_frame, image = C.time_call(lambda: (renderer.draw(), renderer.read())[1], args.repeats)  # noqa: B023 - called in this iteration
                raster, gbuffer = C.time_call(lambda: lightfit.rasterize(base.mesh, camera), args.repeats)  # noqa: B023 - called in this iteration
                shade, ours = C.time_call(
                    lambda: lightfit.render_gbuffer(gbuffer, base.rig, base.material, linear, effects),  # noqa: B023 - called in this iteration
                    args.repeats,
                )
            except Exception as error:
                traceback.print_exc()
                rows.append(
                    {"capture": name, "size": size, "error": f"{type(error).__name__}: {error}"[:200]}
                )
                continue
            ours = np.asarray(ours, np.float64)
            gl_mask = image[..., 3] > 0.5
            lf_mask = np.asarray(gbuffer.mask)
            both = gl_mask & lf_mask
            diff = np.abs(image[..., :3].astype(np.float64) - ours)[both]
            row = {"capture": name, "size": size, "faces": int(np.asarray(base.mesh.faces).shape[0]),
                   "fg_pixels": int(lf_mask.sum()), "gl": info,
                   "gl_draw_s": gl_draw.median_s, "gl_frame_s": gl_frame.median_s,
                   "lf_raster_s": raster.median_s, "lf_shade_s": shade.median_s,
                   "lf_frame_s": raster.median_s + shade.median_s,
                   "lf_first_s": raster.first_s + shade.first_s,
                   "ratio_lf_over_gl_frame": (raster.median_s + shade.median_s) / gl_frame.median_s,
                   "max_abs_diff": float(diff.max()) if diff.size else None,
                   "mean_abs_diff": float(diff.mean()) if diff.size else None,
                   "p999_abs_diff": float(np.quantile(diff.max(axis=1), 0.999)) if diff.size else None,
                   "mask_disagree_frac": float((gl_mask ^ lf_mask).sum() / max(lf_mask.sum(), 1))}
            rows.append(row)
            C.log(
                f"  {name} {size}^2: GL frame {row['gl_frame_s']:.3g}s (draw {row['gl_draw_s']:.3g}s)  "
                f"lightfit {row['lf_frame_s']:.3g}s (raster {row['lf_raster_s']:.3g}s + shade "
                f"{row['lf_shade_s']:.3g}s)  |diff| max {C.fmt(row['max_abs_diff'])} mean "
                f"{C.fmt(row['mean_abs_diff'])}  mask disagree {row['mask_disagree_frac']:.2%}"
            )
    ctx.release()
    return rows, info


def _resized(camera, size: int):
    """The same view at ``size`` x ``size`` (intrinsics scaled about the pixel-center convention)."""
    scale = size / camera.width
    K = np.asarray(camera.K, np.float64).copy()
    K[0, 0] *= scale
    K[1, 1] *= scale
    K[0, 2] = (K[0, 2] + 0.5) * scale - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * scale - 0.5
    return lightfit.Camera(K=K, R=camera.R, t=camera.t, width=size, height=size)


# ---------------------------------------------------------------------------------------------- main


def parse(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--quick", action="store_true", help="dir1 at 64^2, two learning rates, small renders"
    )
    parser.add_argument("--out", type=Path, default=C.DEFAULT_OUT)
    parser.add_argument(
        "--only",
        default=",".join(PARTS),
        help=f"comma list of parts: {','.join(PARTS)}; 'report' (with --append) only rebuilds "
        "the Markdown from the CSVs",
    )
    parser.add_argument("--captures", default=None, help="fitting captures (default dir1,dir_point)")
    parser.add_argument("--size", type=int, default=None, help="fitting resolution (default 128; GPU 512)")
    parser.add_argument("--lrs", default=None, help="Adam learning rates (default 1e-3,3e-3,1e-2,3e-2,1e-1)")
    parser.add_argument("--adam-budget", type=float, default=10.0, help="Adam time budget, in LM solve times")
    parser.add_argument("--adam-max-steps", type=int, default=20000)
    parser.add_argument("--chunk", type=int, default=25, help="Adam steps per jitted chunk")
    parser.add_argument(
        "--delta-chi2", type=float, default=0.01, help="equal accuracy: chi2 within this of C_ref"
    )
    parser.add_argument(
        "--gl-sizes", default=None, help="render sizes (default 256,512,1024; GPU up to 2048)"
    )
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--source", default="auto", choices=("auto", "data_synth", "numpy"))
    parser.add_argument("--tag", default=None)
    parser.add_argument("--append", action="store_true",
                        help="merge into existing CSVs of the same tag (for runs split over invocations)")
    args = parser.parse_args(argv)
    gpu = jax.default_backend() != "cpu"
    args.parts = [p for p in args.only.split(",") if p]
    args.captures = (
        args.captures.split(",") if args.captures else (["dir1"] if args.quick else ["dir1", "dir_point"])
    )
    args.size = args.size or (64 if args.quick else (512 if gpu else 128))
    args.lrs = [float(v) for v in args.lrs.split(",")] if args.lrs else (
        [1e-2, 3e-2] if args.quick else [1e-3, 3e-3, 1e-2, 3e-2, 1e-1])
    args.gl_sizes = [int(v) for v in args.gl_sizes.split(",")] if args.gl_sizes else (
        [128, 256] if args.quick else ([256, 512, 1024, 2048] if gpu else [256, 512, 1024]))
    args.gl_captures = ["dir1"] if args.quick else ["dir1", "dir_point"]
    return args


FIT_COLUMNS = [
    ("capture", "capture"),
    ("pixels", "P"),
    ("method", "method"),
    ("lr", "lr"),
    ("steps", "steps/nfev"),
    ("time_s", "time s"),
    ("time_to_reach_s", "time to reach s"),
    ("ratio_time_to_reach", "x LM (reach)"),
    ("ratio_time", "x LM (total)"),
    ("delta_chi2", "Δχ² vs best"),
    ("reached", "reached"),
    ("dir_err_deg", "dir err deg"),
    ("err_over_crb", "err/CRB"),
    ("status", "status"),
]
GL_COLUMNS = [
    ("capture", "capture"),
    ("size", "size"),
    ("fg_pixels", "fg px"),
    ("gl_draw_s", "GL draw s"),
    ("gl_frame_s", "GL draw+read s"),
    ("lf_raster_s", "lightfit raster s"),
    ("lf_shade_s", "lightfit shade s"),
    ("lf_frame_s", "lightfit frame s"),
    ("ratio_lf_over_gl_frame", "lightfit / GL"),
    ("max_abs_diff", "max |diff|"),
    ("mean_abs_diff", "mean |diff|"),
    ("p999_abs_diff", "99.9% |diff|"),
    ("mask_disagree_frac", "mask disagree"),
    ("error", "error"),
]


def main(argv=None) -> int:
    args = parse(argv)
    args.repeats = max(args.repeats, 1)
    machine = C.machine_info(args.quick)
    tag = args.tag or C.device_tag()
    C.log(f"peers on {machine['device']} ({machine['cpu']}, load {machine['load_avg_1_5_15']}): {args.parts}")
    sections = []
    # With --append, a part not run now is still reported from its CSV, so a sweep split into
    # `--only scipy,optax` and `--only opengl` ends with one complete Markdown file.
    fit_path = C.output_path(args.out, "peers", ".csv", tag)
    gl_path = C.output_path(args.out, "peers_opengl", ".csv", tag)
    fit_rows = C.previous_rows(fit_path, args.append)
    if "scipy" in args.parts or "optax" in args.parts:
        fit_rows = C.merge_rows(
            fit_rows,
            [dict(r, size=args.size, measured=machine["date"]) for r in fit_peers(args, args.parts, machine)],
            lambda r: (r.get("capture"), r.get("pixels"), r.get("method"), r.get("lr")),
        )
        C.write_csv(fit_path, fit_rows, machine)
    if fit_rows:
        sizes = sorted({str(r.get("size") or args.size) for r in fit_rows})
        shown = [r for r in fit_rows if r["method"] != "optax-adam" or r.get("best_lr")]
        sections.append(
            (
                "Fitting peers at equal accuracy",
                (
                    f"Same start (lightfit's best closed-form start), same pixels and weights; "
                    f"{', '.join(size + '^2' for size in sizes)} images. Equal accuracy = χ² within "
                    f"{args.delta_chi2:g} of the best final χ² of any "
                    "method (float64 NumPy cost on each method's parameters). `x LM` = peer time / lightfit "
                    "LM time, measured in the same run. lightfit's time is to its own convergence (an upper "
                    "bound of its time to reach). Adam: the best learning rate of the grid is shown; all "
                    "are in the CSV.\n\n"
                    + C.markdown_table(shown, FIT_COLUMNS)
                ),
            )
        )
        adam = [r for r in fit_rows if r["method"] == "optax-adam"]
        if adam:
            sections.append(("Adam learning-rate grid", C.markdown_table(adam, FIT_COLUMNS)))
    gl_rows = C.previous_rows(gl_path, args.append)
    info = gl_rows[0].get("gl") if gl_rows else None
    if "opengl" in args.parts:
        new_rows, info = opengl_peer(args, machine)
        gl_rows = C.merge_rows(gl_rows, [dict(r, measured=machine["date"]) for r in new_rows],
                               lambda r: (r.get("capture"), r.get("size"))) if new_rows else []
        if gl_rows:
            C.write_csv(gl_path, gl_rows, machine)
    if "opengl" in args.parts or gl_rows:
        sections.append(
            (
                "Forward rendering: OpenGL (moderngl) vs lightfit",
                (
                    f"OpenGL: {info}. Same mesh, OpenCV camera, material and lights (linear output, exposure "
                    "applied, clipped). GL draw = clear + draw + glFinish; GL draw+read adds the float "
                    "framebuffer read-back; lightfit frame = `rasterize` + `render_gbuffer` (steady state). "
                    "|diff| on pixels both cover; `mask disagree` = pixels covered by one only (silhouette "
                    "edge rules), over the foreground.\n\n"
                    + (C.markdown_table(gl_rows, GL_COLUMNS) if gl_rows else f"skipped: {info}")
                ),
            )
        )
    if not any(part in args.parts for part in PARTS):  # report only: the machine is the one that measured
        machine = next((C.read_machine(path) for path in (fit_path, gl_path) if path.exists()), machine)
    md = C.write_markdown(
        C.output_path(args.out, "peers", ".md", tag), "Peers side by side", machine, sections
    )
    C.log(f"wrote {md}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
