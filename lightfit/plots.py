"""Figures of a fit for the ``lightfit`` command: ``fit.png`` (observed | fitted | residual, one row per view)
and ``convergence.png`` (cost per solver step, log scale).

Matplotlib is imported lazily, inside the functions, and only its object-oriented API is used (a
``Figure`` on an Agg canvas): nothing here touches pyplot's global state or the process's backend.
Figures are written atomically (`lightfit.capture.atomic`: a temporary file in the same folder, then
``os.replace``), with the umask's file mode.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

MAX_ROWS = 8  # fit.png shows at most this many views (the first ones); the title says when some are left out


@dataclasses.dataclass(frozen=True)
class ViewPanels:
    """One row of ``fit.png``.

    Attributes:
        name: the view's name.
        observed: ``(H, W, 3)`` display values in ``[0, 1]`` (sRGB-encoded) of the photograph.
        fitted: ``(H, W, 3)`` display values of the fitted model rendered from the same camera.
        residual: ``(H, W)`` observed minus fitted, channel mean, NaN outside the pixels the fit used.
        residual_label: what ``residual`` is in, e.g. ``"(obs - fit) / sigma"``.
    """

    name: str
    observed: np.ndarray
    fitted: np.ndarray
    residual: np.ndarray
    residual_label: str


def view_panels(capture, result, views: Sequence | None = None) -> list[ViewPanels]:
    """Render ``result``'s rig and material from each view's camera and compare with the photograph.

    The residual is taken in the linear sensor domain (the fit's); with a noise model (any non-zero variance)
    it is whitened, so ``|r| ~ 1`` is noise and structure stands out. Pixels the fit did not use (background,
    outside the mask, saturated) are NaN.
    """
    from lightfit.effects import Effects
    from lightfit.render import render_gbuffer
    from lightfit.sensor import linear_to_srgb_np, srgb_to_linear_np

    views = capture.views if views is None else views
    effects = Effects.of_lighting(result.rig, result.material, albedo=capture.albedo_source,
                                  shading=capture.shading, specular_model=capture.specular_model,
                                  specular=capture.effects().specular)
    srgb = capture.sensor.srgb
    panels = []
    for view in views:
        gbuffer = capture.gbuffer(view)
        stored = np.asarray(render_gbuffer(gbuffer, result.rig, result.material, capture.sensor, effects),
                            dtype=np.float64)
        fitted_linear = srgb_to_linear_np(stored) if srgb else stored
        observed_linear = np.asarray(capture.linear_pixels(view), dtype=np.float64)
        used = np.asarray(gbuffer.mask, bool) & view.usable
        difference = observed_linear - fitted_linear
        variance = np.asarray(capture.noise.linear_variance(fitted_linear), dtype=np.float64)
        if np.all(variance > 0):
            residual, label = np.mean(difference / np.sqrt(variance), axis=2), "(obs - fit) / sigma"
        else:
            residual, label = np.mean(difference, axis=2), "obs - fit (linear)"
        residual = np.where(used, residual, np.nan)

        def display(values, encoded):
            values = np.clip(np.asarray(values, dtype=np.float64), 0.0, 1.0)
            return values if encoded else linear_to_srgb_np(values)

        panels.append(ViewPanels(view.name, display(view.pixels, srgb), display(stored, srgb), residual,
                                 label))
    return panels


def _new_figure(width_in: float, height_in: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width_in, height_in), dpi=100, layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def _save(figure, path: str | os.PathLike) -> Path:
    from lightfit.capture.atomic import atomic_path

    path = Path(path)
    with atomic_path(path) as temp:
        figure.savefig(temp, format="png")
    return path


def save_fit_figure(path: str | os.PathLike, panels: Sequence[ViewPanels], *, title: str = "") -> Path:
    """``fit.png``: per view a row of observed | fitted | residual heat map (diverging, symmetric scale)."""
    shown = list(panels[:MAX_ROWS])
    if len(panels) > len(shown):
        title = f"{title} (first {len(shown)} of {len(panels)} views)".strip()
    aspect = max(p.observed.shape[1] / p.observed.shape[0] for p in shown) if shown else 1.0
    figure = _new_figure(3 * 2.6 * aspect + 0.8, 2.6 * max(len(shown), 1) + 0.5)
    if title:
        figure.suptitle(title, fontsize=10)
    axes = figure.subplots(max(len(shown), 1), 3, squeeze=False)
    for row, panel in zip(axes, shown, strict=False):  # one row of axes even when there is no panel
        finite = np.abs(panel.residual[np.isfinite(panel.residual)])
        limit = float(np.percentile(finite, 99)) if finite.size else 1.0
        limit = max(limit, 3.0 if "sigma" in panel.residual_label else 1e-6)
        row[0].imshow(panel.observed, interpolation="nearest")
        row[0].set_title(f"{panel.name}: observed", fontsize=9)
        row[1].imshow(panel.fitted, interpolation="nearest")
        row[1].set_title("fitted", fontsize=9)
        image = row[2].imshow(panel.residual, cmap="RdBu_r", vmin=-limit, vmax=limit, interpolation="nearest")
        row[2].set_facecolor("0.85")
        row[2].set_title(f"residual {panel.residual_label}", fontsize=9)
        figure.colorbar(image, ax=row[2], shrink=0.85)
        for ax in row:
            ax.set_xticks([])
            ax.set_yticks([])
    return _save(figure, path)


def save_convergence_figure(path: str | os.PathLike, history: np.ndarray | None, *, title: str = "") -> Path:
    """``convergence.png``: the cost ``0.5 chi^2`` after each solver step (step 0 is the start), log y."""
    figure = _new_figure(6.0, 4.0)
    ax = figure.subplots()
    costs = None if history is None else np.asarray(history, dtype=np.float64)
    if costs is not None and costs.size and np.any(np.isfinite(costs) & (costs > 0)):
        steps = np.arange(costs.size)
        ax.semilogy(steps, np.where(costs > 0, costs, np.nan), marker="o", markersize=3)
        ax.set_xlabel("solver step")
        ax.set_ylabel("cost (0.5 chi-square)")
        ax.grid(True, which="both", alpha=0.3)
        ax.annotate(f"final {costs[-1]:.6g}", xy=(steps[-1], costs[-1]), xytext=(-10, 10),
                    textcoords="offset points", ha="right", fontsize=8)
    else:
        ax.text(0.5, 0.5, "no cost history recorded", ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=10)
    return _save(figure, path)
