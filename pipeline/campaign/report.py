"""A campaign's report: pass rate with its confidence interval, each metric's
distribution, the worst runs with their recordings, failure rate against each
varied key; as JSON, Markdown, PNG plots and one self-contained HTML page."""

from __future__ import annotations

import base64
import contextlib
import html
import io
import itertools
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline.campaign.spec import DISTRIBUTED, METRICS

if TYPE_CHECKING:
    from pipeline.campaign.campaign import CampaignResult, RunRecord

#: the pass rate's interval: Wilson's score interval at this normal quantile (95 %)
CI_Z = 1.959963984540054
#: a numeric key's failure rate is shown over this many bins of equal counts
KEY_BINS = 8
#: a key with at most this many distinct values is plotted per value
CATEGORICAL_MAX_VALUES = 12
WORST_SHOWN = 20
FAILED_SHOWN = 50


def wilson(k: int, n: int, z: float = CI_Z) -> tuple[float, float]:
    """Wilson score interval of a share ``k / n``: (low, high), both in [0, 1]."""
    if n <= 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def _number(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def distributions(records: list[RunRecord]) -> dict[str, dict[str, float | int]]:
    """Per metric: runs with a value, min, 5th, 50th, 95th percentile, max, mean."""
    out: dict[str, dict[str, float | int]] = {}
    for name in DISTRIBUTED:
        xs = [x for r in records if r.metrics is not None
              if (x := _number(r.metrics.get(name))) is not None]
        if not xs:
            continue
        a = np.asarray(xs, dtype=np.float64)
        out[name] = {"n": len(xs), "min": float(a.min()), "p5": float(np.percentile(a, 5)),
                     "p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)),
                     "max": float(a.max()), "mean": float(a.mean())}
    return out


def _key_values(records: list[RunRecord]) -> dict[str, list[str]]:
    keys: dict[str, list[str]] = {"scenario": [r.draw.scenario.stem for r in records]}
    names = sorted({k for r in records for k in r.draw.values if k != "seed"})
    for k in names:
        keys[k] = [r.draw.values.get(k, "") for r in records]
    kinds = sorted({f["kind"] for r in records for f in r.draw.drawn_faults})
    for kind in kinds:
        keys[f"fault {kind}"] = ["yes" if any(f["kind"] == kind for f in r.draw.drawn_faults)
                                 else "no" for r in records]
    return keys


def failure_by_key(records: list[RunRecord]) -> dict[str, list[dict[str, Any]]]:
    """For each varied key: bins (numeric) or values (few), each with its runs,
    failures and the failure rate's interval."""
    out: dict[str, list[dict[str, Any]]] = {}
    failed = np.array([not r.passed for r in records])
    for key, vals in _key_values(records).items():
        nums = [_parse_float(v) for v in vals]
        rows: list[dict[str, Any]] = []
        distinct = sorted(set(vals))
        if all(x is not None for x in nums) and len(distinct) > CATEGORICAL_MAX_VALUES:
            a = np.asarray(nums, dtype=np.float64)
            edges = np.unique(np.quantile(a, np.linspace(0, 1, KEY_BINS + 1)))
            for lo, hi in itertools.pairwise(edges):
                sel = (a >= lo) & ((a <= hi) if hi == edges[-1] else (a < hi))
                n, k = int(sel.sum()), int(failed[sel].sum())
                rows.append({"label": f"{lo:.4g}-{hi:.4g}", "x": float((lo + hi) / 2),
                             "runs": n, "failed": k, "ci": wilson(k, n)})
        else:
            order = sorted(distinct, key=lambda v: (_parse_float(v) is None,
                                                    _parse_float(v) or 0.0, v))
            for v in order:
                sel = np.array([x == v for x in vals])
                n, k = int(sel.sum()), int(failed[sel].sum())
                rows.append({"label": v, "x": None, "runs": n, "failed": k,
                             "ci": wilson(k, n)})
        out[key] = rows
    return out


def _parse_float(v: str) -> float | None:
    try:
        f = float(v)
    except ValueError:
        return None
    return f if math.isfinite(f) else None


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    return buf.getvalue()


def plots(records: list[RunRecord]) -> dict[str, bytes]:
    """PNG images by file name: failure rate against each key, each metric's
    histogram."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    out: dict[str, bytes] = {}
    for key, rows in failure_by_key(records).items():
        fig = Figure(figsize=(6, 3.2))
        ax = fig.add_subplot()
        rates = [r["failed"] / r["runs"] if r["runs"] else 0.0 for r in rows]
        # (the interval holds the rate; max() keeps rounding from making a bar negative)
        lo = [max(0.0, rate - r["ci"][0]) for rate, r in zip(rates, rows, strict=True)]
        hi = [max(0.0, r["ci"][1] - rate) for rate, r in zip(rates, rows, strict=True)]
        xs = list(range(len(rows)))
        ax.bar(xs, [100 * x for x in rates], color="#c0392b", alpha=0.8)
        ax.errorbar(xs, [100 * x for x in rates], yerr=[[100 * x for x in lo],
                                                        [100 * x for x in hi]],
                    fmt="none", ecolor="black", capsize=3)
        ax.set_xticks(xs, [r["label"] for r in rows], rotation=30, ha="right", fontsize=7)
        ax.set_ylabel("failed runs, %")
        ax.set_ylim(0, 100)
        ax.set_title(f"failure rate against {key} (95 % interval)", fontsize=9)
        fig.tight_layout()
        out[f"failure-{_slug(key)}.png"] = _png(fig)
    for name, _ in distributions(records).items():
        vals = [x for r in records if r.metrics is not None
                if (x := _number(r.metrics.get(name))) is not None]
        fig = Figure(figsize=(6, 3.0))
        ax = fig.add_subplot()
        ax.hist(vals, bins=min(40, max(5, len(set(vals)))), color="#2c7fb8")
        ax.set_title(f"{name}: {METRICS.get(name, '')}", fontsize=9)
        ax.set_ylabel("runs")
        fig.tight_layout()
        out[f"metric-{_slug(name)}.png"] = _png(fig)
    return out


def _slug(s: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in s).strip("-")


def summary(res: CampaignResult) -> dict[str, Any]:
    recs = res.records
    n = len(recs)
    k = sum(r.passed for r in recs)
    lo, hi = wilson(k, n)
    crit = {}
    for c in res.campaign.criteria:
        crit[c.text] = {"failed": sum(c.text in r.failed for r in recs),
                        "not_applicable": sum(c.text in r.not_applicable for r in recs)}
    problems = campaign_problems(res)
    return {"spec": str(res.campaign.path), "seed": res.seed, "engine": res.engine,
            "campaign_problems": problems,
            "runs": n, "passed": k, "failed": n - k,
            "errors": sum(r.error is not None for r in recs),
            "pass_rate": k / n if n else None, "pass_rate_ci95": [lo, hi],
            "criteria": crit, "retried": res.retried,
            "steered": sum(bool((r.metrics or {}).get("steered")) for r in recs),
            "kept": sum(r.kept is not None for r in recs),
            "irreproducible": [r.draw.index for r in res.irreproducible],
            "wall_s": round(res.wall_s, 1), "notes": list(res.notes)}


def campaign_problems(res: CampaignResult) -> list[str]:
    """Why the campaign fails as a whole though its runs may pass: too few runs
    steered, or a criterion no run could be judged by."""
    recs = res.records
    out = []
    n = len(recs)
    steered = sum(bool((r.metrics or {}).get("steered")) for r in recs)
    need = res.campaign.config.min_steered_share
    if n and steered / n < need:
        out.append(f"{steered} of {n} runs steered ({100 * steered / n:.1f} %), "
                   f"min_steered_share is {100 * need:.0f} %")
    for c in res.campaign.criteria:
        if n and all(c.text in r.not_applicable for r in recs if r.error is None) and any(
                r.error is None for r in recs):
            out.append(f"'{c.text}' applied to no run (no run measured {c.metric})")
    return out


def _run_json(r: RunRecord) -> dict[str, Any]:
    return {"index": r.draw.index, "scenario": str(r.draw.scenario),
            "values": r.draw.values, "faults": list(r.draw.faults),
            "passed": r.passed, "failed": r.failed, "not_applicable": r.not_applicable,
            "error": r.error, "attempts": r.attempts, "kept": r.kept,
            "reproduced": r.reproduced, "metrics": r.metrics}


def rank_worst(records: list[RunRecord], metric: str, largest: bool, count: int
               ) -> list[RunRecord]:
    """The ``count`` runs with the largest (or smallest) finite ``metric``; ties by
    run index."""
    have = [(v, r) for r in records if r.metrics is not None
            if (v := _number(r.metrics.get(metric))) is not None]
    have.sort(key=lambda vr: (-vr[0] if largest else vr[0], vr[1].draw.index))
    return [r for _, r in have[:count]]


def _worst_list(res: CampaignResult) -> list[RunRecord]:
    w = res.campaign.config.worst
    return rank_worst(res.records, w.metric, w.largest, WORST_SHOWN)


def _fmt(v: Any) -> str:
    x = _number(v)
    return f"{x:.4g}" if x is not None else str(v)


def _settings(r: RunRecord) -> str:
    """The run's drawn keys by their last name (the full key where two share one),
    and its faults with their onsets."""
    keys = [k for k in r.draw.values if k != "seed"]
    last = [k.rsplit(".", 1)[-1] for k in keys]
    parts = []
    for k, name in zip(keys, last, strict=True):
        v = r.draw.values[k]
        x = _parse_float(v)
        shown = _fmt(x) if x is not None and "." in v else v
        parts.append(f"{name if last.count(name) == 1 else k}={shown}")
    parts += [f"{f['kind']}@{_fmt(_parse_float(f.get('at_s', '')))}s"
              for f in r.draw.drawn_faults]
    return ", ".join(parts)


def _link(r: RunRecord) -> tuple[str, str]:
    if r.kept is None:
        return ("", "")
    d = f"runs/{r.draw.index:05d}"
    return (f"{d}/run.mcap", f"{d}/scenario.yaml")


def markdown(res: CampaignResult) -> str:
    s = summary(res)
    lo, hi = s["pass_rate_ci95"]
    rate = s["pass_rate"] or 0.0
    lines = [f"# Campaign {res.campaign.path.name}", "",
             f"{s['runs']} runs (seed {s['seed']}, engine {s['engine']}): {s['passed']} passed, "
             f"{s['failed']} failed ({s['errors']} errors), {s['steered']} steered; pass rate "
             f"{100 * rate:.1f} % "
             f"(95 % interval {100 * lo:.1f}-{100 * hi:.1f} %). Runs lost with their worker "
             f"and retried: {s['retried']}. Kept recordings: {s['kept']}. "
             f"Irreproducible kept runs: {len(s['irreproducible'])}.", "",
             *(f"**The campaign fails:** {p}." for p in s["campaign_problems"]),
             *(f"**Note:** {n}." for n in res.notes),
             "", "| criterion | failed | not applicable |", "|---|---|---|"]
    for text, c in s["criteria"].items():
        lines.append(f"| `{text}` | {c['failed']} | {c['not_applicable']} |")
    lines += ["", "| metric | runs | min | p5 | median | p95 | max | mean |",
              "|---|---|---|---|---|---|---|---|"]
    for name, d in distributions(res.records).items():
        lines.append(f"| {name} | {d['n']} | {d['min']:.4g} | {d['p5']:.4g} | {d['p50']:.4g} "
                     f"| {d['p95']:.4g} | {d['max']:.4g} | {d['mean']:.4g} |")
    w = res.campaign.config.worst
    lines += ["", f"Worst by {w.metric}:", "",
              "| run | scenario | settings | value | verdict | recording |",
              "|---|---|---|---|---|---|"]
    for r in _worst_list(res):
        mcap, _ = _link(r)
        v = _fmt((r.metrics or {}).get(w.metric))
        lines.append(f"| {r.draw.index} | {r.draw.scenario.stem} | {_settings(r)} | {v} | "
                     f"{'pass' if r.passed else 'FAIL'} | {mcap or '-'} |")
    bad = [r for r in res.records if not r.passed]
    if bad:
        lines += ["", "Failed runs:", "", "| run | scenario | settings | why | recording |",
                  "|---|---|---|---|---|"]
        for r in bad[:FAILED_SHOWN]:
            mcap, _ = _link(r)
            why = r.error or "; ".join(r.failed)
            lines.append(f"| {r.draw.index} | {r.draw.scenario.stem} | {_settings(r)} | {why} "
                         f"| {mcap or '-'} |")
    return "\n".join(lines) + "\n"


_CSS = """body{font-family:sans-serif;margin:1.5em;max-width:1100px;color:#222}
table{border-collapse:collapse;margin:0.6em 0;font-size:13px}
td,th{border:1px solid #bbb;padding:3px 7px;text-align:left}
th{background:#eee}.fail{color:#b00;font-weight:bold}.pass{color:#070}
img{max-width:100%;margin:4px 0}.grid{display:flex;flex-wrap:wrap;gap:8px}
.grid img{width:520px}"""


def page(res: CampaignResult, images: dict[str, bytes]) -> str:
    """One self-contained HTML page: the tables, the plots inline, relative links to
    the kept recordings."""
    s = summary(res)
    e = html.escape
    lo, hi = s["pass_rate_ci95"]
    rate = s["pass_rate"] or 0.0
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>Campaign "
             f"{e(res.campaign.path.name)}</title><style>{_CSS}</style></head><body>",
             f"<h1>Campaign {e(res.campaign.path.name)}</h1>",
             f"<p>{e(res.campaign.config.description)}</p>",
             f"<p><b>{s['runs']}</b> runs (seed {s['seed']}, engine {e(s['engine'])}, "
             f"{s['wall_s']} s): <span class='pass'>{s['passed']} passed</span>, "
             f"<span class='fail'>{s['failed']} failed</span> ({s['errors']} errors); "
             f"{s['steered']} engaged and steered. "
             f"Pass rate <b>{100 * rate:.1f} %</b> (95 % interval {100 * lo:.1f}-"
             f"{100 * hi:.1f} %). Retried after a lost worker: {s['retried']}. "
             f"Irreproducible kept runs: {len(s['irreproducible'])}.</p>",
             *(f"<p class='fail'>The campaign fails: {e(p)}.</p>"
               for p in s["campaign_problems"]),
             *(f"<p class='fail'>{e(n)}.</p>" for n in res.notes),
             "<h2>Criteria</h2><table><tr><th>criterion</th><th>failed</th>"
             "<th>not applicable</th></tr>"]
    for text, c in s["criteria"].items():
        parts.append(f"<tr><td><code>{e(text)}</code></td><td>{c['failed']}</td>"
                     f"<td>{c['not_applicable']}</td></tr>")
    parts.append("</table><h2>Metrics</h2><table><tr><th>metric</th><th>runs</th><th>min</th>"
                 "<th>p5</th><th>median</th><th>p95</th><th>max</th><th>mean</th></tr>")
    for name, d in distributions(res.records).items():
        parts.append(f"<tr><td title='{e(METRICS.get(name, ''))}'>{e(name)}</td><td>{d['n']}"
                     + "".join(f"</td><td>{d[k]:.4g}" for k in ("min", "p5", "p50", "p95",
                                                              "max", "mean")) + "</td></tr>")
    w = res.campaign.config.worst
    parts.append(f"</table><h2>Worst runs by {e(w.metric)}</h2><table><tr><th>run</th>"
                 "<th>scenario</th><th>settings</th><th>value</th><th>verdict</th>"
                 "<th>recording</th><th>scenario file</th></tr>")

    def row(r: RunRecord, value: str) -> str:
        mcap, yml = _link(r)
        verdict = ("<span class='pass'>pass</span>" if r.passed else
                   f"<span class='fail'>FAIL</span> {e(r.error or '; '.join(r.failed))}")
        links = (f"<td><a href='{e(mcap)}'>run.mcap</a></td><td><a href='{e(yml)}'>"
                 "scenario.yaml</a></td>") if mcap else "<td>-</td><td>-</td>"
        return (f"<tr><td>{r.draw.index}</td><td>{e(r.draw.scenario.stem)}</td>"
                f"<td>{e(_settings(r))}</td><td>{e(value)}</td><td>{verdict}</td>{links}</tr>")

    for r in _worst_list(res):
        parts.append(row(r, _fmt((r.metrics or {}).get(w.metric))))
    parts.append("</table>")
    bad = [r for r in res.records if not r.passed]
    if bad:
        parts.append(f"<h2>Failed runs ({len(bad)})</h2><table><tr><th>run</th><th>scenario"
                     "</th><th>settings</th><th></th><th>verdict</th><th>recording</th>"
                     "<th>scenario file</th></tr>")
        parts += [row(r, "") for r in bad[:FAILED_SHOWN]]
        parts.append("</table>")
    parts.append("<h2>Failure rate against each varied key</h2><div class='grid'>")
    for name, data in images.items():
        if name.startswith("failure-"):
            parts.append(f"<img alt='{e(name)}' src='data:image/png;base64,"
                         f"{base64.b64encode(data).decode()}'>")
    parts.append("</div><h2>Metric distributions</h2><div class='grid'>")
    for name, data in images.items():
        if name.startswith("metric-"):
            parts.append(f"<img alt='{e(name)}' src='data:image/png;base64,"
                         f"{base64.b64encode(data).decode()}'>")
    parts.append("</div></body></html>")
    return "\n".join(parts)


def write_file(path: Path, data: bytes | str) -> None:
    """Write through a new file renamed over ``path``: a symlink planted at
    ``path`` is replaced, never followed, and a reader never sees half a file."""
    import os
    import tempfile

    raw = data.encode() if isinstance(data, str) else data
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(raw)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_report(res: CampaignResult, out: Path) -> None:
    """``report.json``, ``report.md``, ``report.html`` and ``plots/`` in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    images = plots(res.records)
    (out / "plots").mkdir(exist_ok=True)
    for name, data in images.items():
        write_file(out / "plots" / name, data)
    doc = {"summary": summary(res), "distributions": distributions(res.records),
           "failure_by_key": failure_by_key(res.records),
           "runs": [_run_json(r) for r in res.records]}
    write_file(out / "report.json", json.dumps(doc, indent=1, default=str))
    write_file(out / "report.md", markdown(res))
    write_file(out / "report.html", page(res, images))
