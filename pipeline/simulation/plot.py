"""Pictures of a simulated run: the path and rows from above, and the lateral
error against distance (as 001's Fig. 10 and 11)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from drivers.sim.field import Plants


def draw_run(path: Path, run: Any, res: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pipeline.simulation.run import _lateral_errors

    w = run.world
    tr = w.truth
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(13, 7.5), gridspec_kw={"height_ratios": [1, 1]})
    p = w.field.plants
    crop = p.row != Plants.WEED_ROW
    x_end = max(tr.x) + 2
    sel = crop & (p.x < x_end) & (p.x > min(tr.x) - 2)
    a1.plot(p.x[sel], p.y[sel], ".", color="green", ms=1, label="crop")
    weeds = (p.row == Plants.WEED_ROW) & (p.x < x_end)
    if weeds.any():
        a1.plot(p.x[weeds], p.y[weeds], ".", color="olive", ms=2, alpha=0.5, label="weeds")
    fp = w.field.path
    ok = fp.x < x_end
    a1.plot(fp.x[ok], fp.y[ok], "k--", lw=0.8, label="line to follow")
    a1.plot(tr.x, tr.y, "r-", lw=1.2, label="vehicle (reference point)")
    a1.set_aspect("auto")
    a1.set_xlabel("x (m, east)")
    a1.set_ylabel("y (m, north)")
    a1.legend(loc="upper right", fontsize=8)
    a1.set_title(run.scen.config.description or str(run.scen.path))
    dist, err = _lateral_errors(run)
    a2.plot(dist, err * 100, "b-", lw=1)
    a2.axhline(0, color="k", lw=0.5)
    a2.set_xlabel("distance along the path (m)")
    a2.set_ylabel("lateral error (cm, left +)")
    rms = res.get("rms_m")
    a2.set_title(f"RMS {rms * 100:.1f} cm, max {res['max_abs_m'] * 100:.1f} cm, plants run over "
                 f"{res['plants_run_over']}" if rms is not None else "lateral error")
    for f in res.get("faults", []):
        if f["state"] == "on":
            k = int(np.searchsorted(np.array(tr.t_ns), w.t0_ns + int(f["t_s"] * 1e9)))
            k = min(k, len(tr.odo) - 1)
            a2.axvline(tr.odo[k] + dist[0], color="orange", lw=0.8, ls=":")
            a2.text(tr.odo[k] + dist[0], a2.get_ylim()[1], f["kind"], fontsize=7, rotation=90,
                    va="top", color="orange")
    a2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
