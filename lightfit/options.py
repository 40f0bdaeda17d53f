"""`FitOptions`: how a fit is solved (static data: every field but the acceptance levels, which travel as
`Thresholds` arrays, is part of the compiled program's key).

Solvers: Levenberg–Marquardt (default), Gauss–Newton and Dogleg, and BFGS on the sum of squares. The default
``lm`` runs `lightfit.solver.NormalLevenbergMarquardt` (``linear_solver="structured"``): an optimistix solver
that forms the ``p x p`` normal equations from the structured Jacobian itself, one evaluation per step and
~3 steps for an easy capture (optimistix's LM with lineax took 5-19 and evaluates twice per step), and,
having no lineax operators, it runs under ``shard_map`` (one program for a batch over several devices,
`lightfit.engine.fit_on_devices`). ``lm``, ``gn`` and ``dogleg`` with an explicit lineax linear solver
(``"cholesky"`` = normal equations with Cholesky, the default of gn/dogleg: the Jacobian is tall and thin, so
``J^T J`` is a small dense matrix; ``"svd"`` for rank-deficient problems; ``"qr"`` lineax's QR) are
optimistix's own. On this project's 2-core CPU, lineax's default QR path was seen to return different,
sometimes non-finite, results for identical inputs, so the default is deliberate and repeatability is tested.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Literal

import equinox as eqx
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

from lightfit.numerics import chi2_quantile_999
from lightfit.scene import InvalidSceneError
from lightfit.solver import NormalLevenbergMarquardt

SolverName = Literal["lm", "gn", "dogleg", "bfgs"]
SOLVERS = ("lm", "gn", "dogleg", "bfgs")
ROBUST_LOSSES = ("huber", "cauchy")
LINEAR_SOLVERS: dict[str, Callable[[], lx.AbstractLinearSolver]] = {
    "cholesky": lambda: lx.Normal(lx.Cholesky()),
    "svd": lx.SVD,
    "qr": lx.QR,
}


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """How to solve (static; ``search_misfit`` and ``accept_chi2`` reach the engine as `Thresholds`).

    Attributes:
        solver: ``"lm"`` (Levenberg–Marquardt), ``"gn"`` (Gauss–Newton), ``"dogleg"`` or ``"bfgs"``.
        linear_solver: ``"auto"`` (default: ``"structured"`` for lm, ``"cholesky"`` otherwise; resolved
            when the options are made, so ``FitOptions().linear_solver == "structured"``); ``"structured"``
            (lm only): `lightfit.solver.NormalLevenbergMarquardt`; ``"cholesky"`` (lineax normal equations),
            ``"svd"`` or ``"qr"``: optimistix's solvers with that lineax solver.
        rtol, atol: termination tolerances, applied with an RMS norm to the step in Jacobi-scaled parameters
            (one unit is about one standard error): ``lm`` + ``structured`` stops when its next step is
            below ``atol + rtol |theta|``; optimistix's solvers (Cauchy criterion) when the last
            step was and the change of the whitened residuals too; ``None`` picks 1e-5/1e-3 in float32 and
            1e-8/1e-6 in float64. Steps of 1e-3 standard errors are statistically nothing, while tighter
            settings in float32 never trigger (rounding noise in a converged step is ~1e-4) and the solver
            would run to ``max_steps``.
        max_steps: solver step cap (per solve).
        n_starts: starts of the nonlinear solve. The search (`lightfit.init.search_starts`) keeps twice as
            many distinct rigs; the best is solved first, and with several lights the first ``n_starts``;
            the next ones (up to ``2 n_starts``) only while the fit so far is not adequate (its misfit
            ratio is above ``search_misfit``), so an easy capture costs one solve. A rig with lights of
            two kinds, or two point or area lights whose fixed attributes differ, then solves up to two
            exchange moves of its best solution (two lights swapped: `lightfit.init.exchange_moves`); the
            result's ``starts`` counts those solves too.
        n_candidates: candidate light directions of the search's grid (a Fibonacci set over the camera side;
            point and area lights at every rung of a distance ladder, all crossed with a few shininess
            values; the starts solved first then begin at the shininess of a finer scan their closed-form
            cost prefers); 64 puts a grid direction within ~12 degrees of any light.
        search_misfit: the misfit ratio (reduced chi-square with a noise model; without one, the residual
            variance over the noise variance estimated from neighbouring pixels) above which further starts
            are solved; ``None`` (default) is the acceptance limit `reduced_chi2_limit` (``accept_chi2``):
            an answer the data contradict is never accepted as the only start (a real photo that no start
            fits to its noise level is searched with every start).
        accept_chi2: with a noise model, the largest reduced chi-square (without the robust loss) of an
            acceptable fit; above it the status says ``inadequate`` and ``success`` is false, however cleanly
            the solver stopped. ``None`` (default) is the test the noise model implies: the 99.9% quantile of
            a chi-square with ``ndata - nvarys`` degrees of freedom (about ``1 + 3.1 sqrt(2 / nfree)``), so
            an answer the data contradict at p < 0.001 is never a success. Photos with effects the model
            lacks (interreflections, a non-Phong surface) fit above it even in the right basin: give a
            looser value (e.g. 2) and read the flags. Not applied with a ``robust`` loss (outliers are then
            expected; the flags still report the reduced chi-square).
            See `reduced_chi2_limit`.
        robust: ``None``, ``"huber"`` or ``"cauchy"`` loss on whitened residuals, for outliers such as
            unmodelled shadows; ``robust_scale`` is its transition in units of the noise standard deviation.
        reweight: with a known shot-noise term, recompute the weights at the fitted model and solve again
            (removes the bias of weights taken from noisy observations).
        pixel_fraction: use a random fraction of the usable pixels.
        seed: for candidates and pixel subsampling.
        record_history: also return the cost after each step of the final solve (for convergence plots).
            The default solver keeps that history anyway, so with it this changes no compiled program;
            optimistix's solvers step the final solve again to record it.
        shadows: force cast shadows on (``True``) or off (``False``); ``None`` (default) traces them for a
            non-convex mesh or several objects (`lightfit.shadows.needs_shadows`).
        shadow_rounds: with shadows, at most this many solves, each with the visibility held fixed at the
            previous solve's lights (`lightfit.fitting.fit_shadowed`).
        shadow_margin_deg: with shadows, pixels whose visibility flips when a light moves by this angle
            (seen from the object) are excluded from the fit.
        edge_band: foreground pixels within this many pixels of the G-buffer's silhouette (coverage edge) are
            left out (default 1): a real photo's silhouette pixels mix object and background. 0 keeps them.
        area_grid_bias: ``None`` (default) shades area lights on the grid the capture states; a number ``z``
            refines it after the fit until its quadrature moves no fitted parameter by more than ``z``
            standard errors (`lightfit.fitting.area_grid_bias`; each refinement solves again from the
            solution: accuracy at a cost in time, e.g. 4.6 -> 216 s at 512² for z = 0.3). Host-only.
        search_turns: a fit without a guess (and without cast shadows) that is not a success is fitted again
            with the search's direction grid turned (``seed`` + 1, + 2, ...), up to this many times while
            it fails, keeping the better fit (`lightfit.fitting._turned_searches`); 0 turns it off. Each turn
            compiles its own program, so a failing fit costs more time. Host-only.
    """

    solver: SolverName = "lm"
    linear_solver: str = "auto"
    rtol: float | None = None
    atol: float | None = None
    max_steps: int = 100
    n_starts: int = 4
    n_candidates: int = 64
    search_misfit: float | None = None
    accept_chi2: float | None = None
    robust: str | None = None
    robust_scale: float = 3.0
    reweight: bool = True
    pixel_fraction: float = 1.0
    seed: int = 0
    record_history: bool = False
    shadows: bool | None = None
    shadow_rounds: int = 6
    shadow_margin_deg: float = 1.0
    edge_band: int = 1
    area_grid_bias: float | None = None
    search_turns: int = 2

    def __post_init__(self):
        if self.solver not in SOLVERS:
            raise InvalidSceneError(f"fit: solver must be one of {SOLVERS}, got {self.solver!r}")
        if self.linear_solver == "auto":  # resolved here, so the program key and the report name the choice
            object.__setattr__(self, "linear_solver", "structured" if self.solver == "lm" else "cholesky")
        if self.linear_solver == "structured" and self.solver != "lm":
            raise InvalidSceneError("fit: linear_solver 'structured' is for solver 'lm' only")
        if self.linear_solver not in LINEAR_SOLVERS and self.linear_solver != "structured":
            raise InvalidSceneError(f"fit: linear_solver must be one of {tuple(LINEAR_SOLVERS)}, "
                                    f"got {self.linear_solver!r}")
        if self.robust is not None and self.robust not in ROBUST_LOSSES:
            raise InvalidSceneError(f"fit: robust must be None or one of {ROBUST_LOSSES}, "
                                    f"got {self.robust!r}")
        if self.search_turns < 0:
            raise InvalidSceneError(f"fit: search_turns must be >= 0, got {self.search_turns}")
        if self.max_steps < 1 or self.n_starts < 1 or self.n_candidates < 1:
            raise InvalidSceneError("fit: max_steps, n_starts and n_candidates must be >= 1")
        if self.accept_chi2 is not None and not self.accept_chi2 > 0:
            raise InvalidSceneError(f"fit: accept_chi2 must be > 0, got {self.accept_chi2}")
        if not isinstance(self.edge_band, int) or self.edge_band < 0:
            raise InvalidSceneError(f"fit: edge_band must be an int >= 0, got {self.edge_band!r}")
        if self.area_grid_bias is not None and not self.area_grid_bias > 0:
            raise InvalidSceneError(f"fit: area_grid_bias must be None or > 0, got {self.area_grid_bias!r}")
        if self.search_misfit is not None and not self.search_misfit > 0:
            raise InvalidSceneError(f"fit: search_misfit must be > 0 or None, got {self.search_misfit}")
        if self.shadow_rounds < 1 or not self.shadow_margin_deg >= 0:
            raise InvalidSceneError("fit: shadow_rounds must be >= 1 and shadow_margin_deg >= 0, got "
                                    f"{self.shadow_rounds}, {self.shadow_margin_deg}")

    def reduced_chi2_limit(self, nfree) -> float:
        """The largest acceptable reduced chi-square for ``nfree`` degrees of freedom (see ``accept_chi2``),
        on the host (NumPy, in JAX's default float type: the value `Thresholds.reduced_chi2_limit` gives
        the device code)."""
        if self.accept_chi2 is not None:
            return float(np.asarray(self.accept_chi2, jnp.result_type(float)))
        nfree = np.maximum(np.asarray(nfree, jnp.result_type(float)), 1.0)
        return float(chi2_quantile_999(nfree, xp=np) / nfree)

    def program_key(self) -> FitOptions:
        """These options without the values `Thresholds` carries as arrays (``search_misfit``,
        ``accept_chi2``): the compiled engine program's key, so fits that differ only in those share it."""
        return dataclasses.replace(self, search_misfit=None, accept_chi2=None)

    def for_engine(self) -> FitOptions:
        """These options with the host-only ``edge_band`` (used when pixels are gathered, never on the
        device), ``area_grid_bias`` (a check after the program) and ``search_turns`` (fits after it) at
        their defaults, so that they are not part of the compiled program's key."""
        return dataclasses.replace(self, edge_band=FitOptions.edge_band, area_grid_bias=None,
                                   search_turns=FitOptions.search_turns)

    def tolerances(self, dtype) -> tuple[float, float]:
        double = jnp.dtype(dtype) == jnp.float64
        rtol = self.rtol if self.rtol is not None else (1e-8 if double else 1e-5)
        atol = self.atol if self.atol is not None else (1e-6 if double else 1e-3)
        return rtol, atol

    def make_solver(self, dtype, linearize=None, history_length: int = 0):
        """The optimistix solver. ``lm`` with ``structured`` is `lightfit.solver.NormalLevenbergMarquardt`
        (``linearize(theta, args) -> (r, J)``: the structured Jacobian; ``None`` differentiates the
        residual function; ``history_length``: the per-step costs it keeps); the others are optimistix's
        own with lineax linear solvers."""
        rtol, atol = self.tolerances(dtype)
        norm = optx.rms_norm
        if self.solver == "bfgs":
            return optx.BFGS(rtol=rtol, atol=atol, norm=norm)
        if self.linear_solver == "structured":
            return NormalLevenbergMarquardt(rtol=rtol, atol=atol, norm=norm, linearize=linearize,
                                            history_length=history_length)
        linear = LINEAR_SOLVERS[self.linear_solver]()
        if self.solver == "lm":
            return optx.LevenbergMarquardt(rtol=rtol, atol=atol, norm=norm, linear_solver=linear)
        if self.solver == "gn":
            return optx.GaussNewton(rtol=rtol, atol=atol, norm=norm, linear_solver=linear)
        return optx.Dogleg(rtol=rtol, atol=atol, norm=norm, linear_solver=linear)


class Thresholds(eqx.Module):
    """`FitOptions`' acceptance levels as arrays, inputs of the compiled engine program rather than part of
    its key (a fit with another ``accept_chi2`` or ``search_misfit`` compiles nothing). NaN stands for the
    option's ``None`` (its default rule).

    Attributes:
        search_misfit: ``()`` the misfit ratio above which further starts are solved (NaN: the acceptance
            limit).
        accept_chi2: ``()`` the largest acceptable reduced chi-square (NaN: the 99.9% quantile of a
            chi-square with ``nfree`` degrees of freedom, over ``nfree``).
    """

    search_misfit: Float[Array, ""]
    accept_chi2: Float[Array, ""]

    @classmethod
    def of(cls, options: FitOptions, dtype=None) -> Thresholds:
        dtype = jnp.result_type(float) if dtype is None else dtype

        def value(x):
            return jnp.asarray(jnp.nan if x is None else x, dtype)

        return cls(value(options.search_misfit), value(options.accept_chi2))

    def reduced_chi2_limit(self, nfree):
        """The largest acceptable reduced chi-square for ``nfree`` degrees of freedom (``accept_chi2``)."""
        nfree = jnp.maximum(jnp.asarray(nfree, self.accept_chi2.dtype), 1.0)
        return jnp.where(jnp.isnan(self.accept_chi2), chi2_quantile_999(nfree) / nfree, self.accept_chi2)

    def search_limit(self, nfree):
        """The misfit ratio above which the search solves further starts (``search_misfit``)."""
        return jnp.where(jnp.isnan(self.search_misfit), self.reduced_chi2_limit(nfree), self.search_misfit)
