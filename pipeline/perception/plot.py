"""Pictures of what perception saw: the disparity image beside the elevation map
(rows) or density grid (edge), with the accepted cross-section, the fitted
model or edge line and the navigation point."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from drivers.samples import DepthFrame, DepthUnit
from pipeline.perception.edge import EdgeDetail, EdgeDetector
from pipeline.perception.observation import Observation
from pipeline.perception.rows import RowDetector, RowsDetail

SUBPX = 8.0


def draw(path: Path, frame: DepthFrame, obs: Observation,
         det: RowDetector | EdgeDetector) -> None:
    """Write a PNG of ``obs`` (matplotlib, no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 5), gridspec_kw={"width_ratios": [1.4, 1, 1]})
    d = frame.data.astype(np.float64)
    if frame.unit is DepthUnit.DISPARITY_SUBPX8:
        d = d / SUBPX
    im = axes[0].imshow(np.where(d > 0, d, np.nan), cmap="turbo")
    axes[0].set_title(f"disparity ({frame.unit.value})")
    fig.colorbar(im, ax=axes[0], fraction=0.03)
    title = (f"{obs.mode}: found={obs.found} quality={obs.quality:.2f}"
             + (f" nav=({obs.nav_point_m[0]:.2f}, {obs.nav_point_m[1]:+.3f}) m"
                if obs.nav_point_m else f" ({obs.reason})"))
    if isinstance(obs.detail, RowsDetail):
        _rows(axes[1:], obs, obs.detail)
    elif isinstance(obs.detail, EdgeDetail) and isinstance(det, EdgeDetector):
        _edge(axes[1:], obs, obs.detail, det)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _rows(axes: Any, obs: Observation, dt: RowsDetail) -> None:
    ax = axes[0]
    ext = (dt.y_edges_m[-1], dt.y_edges_m[0], dt.x_edges_m[0], dt.x_edges_m[-1])
    im = ax.imshow(dt.smooth_map, origin="lower", extent=ext, cmap="viridis", aspect="equal")
    ax.set_xlabel("y (m, left positive)")
    ax.set_ylabel("x (m, forward)")
    ax.set_title("smoothed elevation map (m)")
    ax.figure.colorbar(im, ax=ax, fraction=0.04)
    if dt.accepted is not None:
        ax.axhline(dt.accepted.x_m, color="w", lw=1)
    for f in dt.heading_points:
        ax.plot(f.y_m, f.x_m, "o", color="orange", ms=3)
    if dt.heading_line is not None:
        a, b = dt.heading_line
        xs = np.array([dt.x_edges_m[0], dt.x_edges_m[-1]])
        ax.plot(a + b * xs, xs, "--", color="orange", lw=1)
    if obs.nav_point_m is not None:
        ax.plot(obs.nav_point_m[1], obs.nav_point_m[0], "r*", ms=14)
    ax.set_xlim(dt.y_edges_m[-1], dt.y_edges_m[0])
    ax2 = axes[1]
    if dt.accepted is not None:
        i = dt.accepted.index
        ys = 0.5 * (dt.y_edges_m[:-1] + dt.y_edges_m[1:])
        ax2.plot(ys, dt.smooth_map[i], "k.-", ms=3, label="cross-section")
        cell = dt.y_edges_m[1] - dt.y_edges_m[0]
        tau = dt.accepted.tau
        g = dt.model
        h = dt.smooth_map[i]
        lo, hi = np.nanmin(h), np.nanmax(h)
        gy = dt.y_edges_m[0] + (np.arange(g.size) + tau + 0.5) * cell
        ax2.plot(gy, lo + (g - g.min()) / (np.ptp(g) or 1) * (hi - lo), "b-", label="model")
        ax2.axvline(dt.accepted.y_m, color="r", label="navigation point")
        ax2.set_xlim(ys[-1], ys[0])
        ax2.set_title(f"cross-section x = {dt.accepted.x_m:.2f} m, c = {dt.accepted.c:.2f}")
        ax2.legend(fontsize=8)
    ax2.set_xlabel("y (m)")


def _edge(axes: Any, obs: Observation, dt: EdgeDetail, det: EdgeDetector) -> None:
    ax = axes[0]
    dens = dt.density[:, ::-1] if dt.flip else dt.density
    ext = (dt.lateral_edges_m[-1], dt.lateral_edges_m[0], dt.forward_edges_m[0],
           dt.forward_edges_m[-1])
    im = ax.imshow(dens, origin="lower", extent=ext, cmap="magma", aspect="auto")
    ax.figure.colorbar(im, ax=ax, fraction=0.04)
    ax.set_xlabel("lateral under the lens (m, left positive)")
    ax.set_ylabel("forward (m)")
    ax.set_title("density grid and edge cells")
    rows = np.flatnonzero(np.isfinite(dt.edge_cols))
    cell_x = det.cell_x
    for r in rows:
        ax.plot(det.col_to_lateral_m(float(dt.edge_cols[r])),
                det.cfg.forward_min_m + (r + 0.5) * cell_x, "c.", ms=4)
    if dt.line is not None:
        a, b, c = dt.line
        if abs(a) > 1e-9:
            rr = np.array([0.0, dens.shape[0] - 1.0])
            cc = -(b * rr + c) / a
            ax.plot([det.col_to_lateral_m(float(x)) for x in cc],
                    det.cfg.forward_min_m + (rr + 0.5) * cell_x, "c-", lw=1)
    ax.set_xlim(dt.lateral_edges_m[-1], dt.lateral_edges_m[0])
    ax2 = axes[1]
    prof = dt.weighted.sum(axis=0)
    cols = np.arange(prof.size)
    ax2.plot([det.col_to_lateral_m(float(c)) for c in cols], prof, "k-")
    if dt.profile_col is not None:
        ax2.axvline(det.col_to_lateral_m(dt.profile_col), color="r", label="edge (V * profile)")
    if dt.profile_peak_col is not None:
        ax2.axvline(det.col_to_lateral_m(dt.profile_peak_col), color="g", ls="--",
                    label="profile peak")
    conf = dt.confidence
    ax2.set_title(f"cumulative density; CI = {conf.ci:.2f}" if conf else "cumulative density")
    ax2.invert_xaxis()
    ax2.legend(fontsize=8)
