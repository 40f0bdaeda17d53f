"""`FitResult`: what a fit returns, like lmfit's ``MinimizerResult``; `lightfit.report` formats it."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import optimistix as optx

from lightfit.scene import LightRig, Material

# optimistix result names, in the order they are tested; the first is success.
RESULT_NAMES = ("successful", "max_steps_reached", "nonlinear_max_steps_reached", "nonlinear_divergence",
                 "nonfinite", "singular", "breakdown", "stagnation", "conlim", "nonfinite_input")
STATUS_TEXT = {
    "successful": "converged",
    "max_steps_reached": "stopped at max_steps without converging",
    "nonlinear_max_steps_reached": "stopped at max_steps without converging",
    "nonlinear_divergence": "diverged",
    "nonfinite": "non-finite values met",
    "singular": "singular linear system",
    "breakdown": "linear solver breakdown",
    "stagnation": "linear solver stagnated",
    "conlim": "linear system too ill-conditioned",
    "nonfinite_input": "non-finite input",
}



def status_index(result) -> jnp.ndarray:
    """Index into `RESULT_NAMES` of an optimistix result (works under ``vmap``)."""
    flags = jnp.stack([result == getattr(optx.RESULTS, name) for name in RESULT_NAMES])
    return jnp.where(jnp.any(flags), jnp.argmax(flags), len(RESULT_NAMES))


def status_text(index: int) -> tuple[str, bool]:
    """Readable status for a `status_index`, and whether it is success."""
    name = RESULT_NAMES[index] if index < len(RESULT_NAMES) else "unknown"
    return STATUS_TEXT.get(name, name), name == "successful"



@dataclasses.dataclass(frozen=True)
class FitResult:
    """The outcome of a fit, like lmfit's ``MinimizerResult``; `lightfit.report` formats it.

    Attributes:
        rig: the fitted lights (directions unit, intensities linear RGB).
        material: the material with fitted shininess / scales applied.
        names: one name per fitted entry (``lights[0].direction.u``, ``ambient.intensity.r``, ...).
        values: natural value per entry (tilts 0: the direction is reported as a vector; see `params`).
        std: natural standard error per entry: degrees for tilts, linear for intensities, world units for
            positions, ``n`` for shininess; always finite (pseudo-inverse), see ``constrained``.
        constrained: per entry, False where the data do not constrain it (it loads on the Jacobian's null
            space); its ``std`` is then meaningless and reports say "not constrained".
        covariance: ``(p, p)`` covariance of the local parameters at the solution (see `uncertainty`).
        correlation: ``(p, p)`` correlation matrix.
        direction_std_deg: per light, the RMS angular standard error of its direction (directional lights)
            or ``None``.
        cost: ``0.5 * chi2``; chi2, reduced_chi2, ndata, nfree: fit statistics.
        status: ``"converged"`` or why not; success: converged with finite values.
        steps: solver steps of the final solve; starts: how many starts were solved (exchange moves included).
        flags: identifiability warnings in plain words.
        held: parameters held fixed for a gauge or for lack of a term, in words.
        time_s: wall time of the whole fit (rasterization and compilation included).
        solver, linear_solver, precision: how it was solved.
        history: cost after each step of the final solve, when recorded.
        misfit_ratio: how far the residuals are from noise (`lightfit.engine.misfit_ratio`: the reduced
            chi-square with a noise model, else the residual variance over a noise variance estimated from
            neighbouring pixels); ~1 when the model explains the photos.
        rig_evidence: when the rig was chosen by the fit (``kinds="auto"``), the evidence for each light
            added and why the next one was not, in words (`lightfit.fitting.choose_rig`).
        light_views: with one light per image (`lightfit.photometric.per_image_fit_result`), the name of the
            image each light lights (``rig.lights[k]`` lights image ``light_views[k]`` only); else empty.
        albedo: with a per-pixel albedo (`lightfit.photometric.PerImageOptions`), the ``(H, W, 3)`` fitted
            diffuse albedo multiplier on the material's ``kd`` in the images' layout (``nan`` at pixels not
            fitted); else ``None``.
    """

    rig: LightRig
    material: Material
    names: tuple[str, ...]
    values: np.ndarray
    std: np.ndarray
    constrained: np.ndarray
    covariance: np.ndarray
    correlation: np.ndarray
    direction_std_deg: tuple[float | None, ...]
    cost: float
    chi2: float
    reduced_chi2: float
    ndata: int
    nfree: int
    status: str
    success: bool
    steps: int
    starts: int
    flags: tuple[str, ...]
    held: tuple[str, ...]
    time_s: float
    solver: str
    linear_solver: str
    precision: str
    noise_known: bool
    history: np.ndarray | None = None
    misfit_ratio: float = float("nan")
    rig_evidence: tuple[str, ...] = ()
    light_views: tuple[str, ...] = ()
    albedo: np.ndarray | None = None

    @property
    def nvarys(self) -> int:
        return len(self.names)
