"""The summary table printed after ``fit``: one row per light (and ambient) of each result; a rich table on
a terminal, aligned plain text otherwise (one line per light, continuation lines indented)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

from lightfit.cli.console import Console

if TYPE_CHECKING:
    from lightfit.cli.fit import Outcome


def light_summary(result) -> tuple[list[str], list[str]]:
    """Per light: its geometry with uncertainty, and its intensity (for the summary table)."""
    import numpy as np

    from lightfit.scene import AreaLight, DirectionalLight, PointLight

    geometry, intensity = [], []

    def vec(values):
        return "(" + ", ".join(f"{v:.3f}" for v in np.asarray(values, dtype=np.float64).tolist()) + ")"

    for index, light in enumerate(result.rig.lights):
        if isinstance(light, DirectionalLight):
            sigma = result.direction_std_deg[index]
            u = f"lights[{index}].direction.u"
            free = u in result.names and bool(result.constrained[result.names.index(u)])
            shown = f" ± {sigma:.2g}°" if sigma is not None and free and math.isfinite(sigma) else ""
            geometry.append(f"{vec(light.direction)}{shown}")
        elif isinstance(light, PointLight):
            geometry.append(f"at {vec(light.position)}")
        elif isinstance(light, AreaLight):
            geometry.append(f"area {vec(light.center)}")
        intensity.append(vec(light.intensity))
    ambient = np.asarray(result.rig.ambient.intensity)
    if "ambient.intensity.r" in result.names or np.any(ambient > 0):
        geometry.append("ambient")
        intensity.append(vec(ambient))
    if result.rig.environment is not None:
        geometry.append(f"SH environment, order {result.rig.environment.order}")
        intensity.append(f"{vec(result.rig.environment.coefficients[0])} (L[0,0])")
    return geometry, intensity

def summary_rows(outcomes: Sequence[Outcome]) -> list[tuple[str, str, str, str, str, str]]:
    rows = []
    for outcome in outcomes:
        if not outcome.results:
            status = "input error" if outcome.state == "invalid" else outcome.state
            rows.append((outcome.name, status, "-", "-", "-", f"{outcome.seconds:.1f} s"))
            continue
        for view, result in outcome.results:
            geometry, intensity = light_summary(result)
            label = outcome.name if view is None else f"{outcome.name}/{view}"
            rows.append((label, result.status, "\n".join(geometry), "\n".join(intensity), str(result.ndata),
                         f"{result.time_s:.1f} s"))
    return rows


SUMMARY_HEADER = ("capture", "status", "direction ± σ / position", "intensity (r, g, b)", "residuals", "time")


def print_summary(outcomes: Sequence[Outcome], console: Console) -> None:
    if console.quiet or console.json_lines:
        return
    rows = summary_rows(outcomes)
    if console.interactive:
        from rich import box
        from rich.console import Console as RichConsole
        from rich.table import Table

        table = Table(title="lightfit fit: summary", title_justify="left", box=box.SIMPLE_HEAD)
        for index, header in enumerate(SUMMARY_HEADER):
            table.add_column(header, justify="right" if index >= 4 else "left", no_wrap=index != 0)
        styles = {"converged": "green", "input error": "red", "failed": "red"}
        for row in rows:
            table.add_row(*row, style=styles.get(row[1], "yellow"))
        RichConsole().print(table)
        return
    # Plain text: one line per light; a row's further lights go on continuation lines under their columns.
    lines_of_cells = []
    for row in [SUMMARY_HEADER, *rows]:
        cells = [cell.split("\n") for cell in row]
        for k in range(max(len(parts) for parts in cells)):
            lines_of_cells.append(tuple(parts[k] if k < len(parts) else "" for parts in cells))
    widths = [max(len(line[i]) for line in lines_of_cells) for i in range(len(SUMMARY_HEADER))]
    lines = ["summary:"]
    for line in lines_of_cells:
        lines.append("  ".join(cell.ljust(width) if i < 4 else cell.rjust(width)
                               for i, (cell, width) in enumerate(zip(line, widths, strict=True))).rstrip())
    console.out("\n".join(lines))
