"""``rtdom report latency RUN``: an HTML page and PNG plots from a run's recording (MCAP).

Plots: tick-start jitter histogram, per-stage latency (box plot, p50/p99/max), compute per
tick and feature error over time. Prints a table of p50/p99/max for the same figures and
writes ``latency.json`` in the benchmark JSON shape. Runs offline, never in the loop.
"""

from __future__ import annotations

import html
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from rtdom.runtime.recording import STAGE_NAMES, read_run
from rtdom.stats import latency_stats


def latency_metrics(rows: np.ndarray) -> dict[str, dict[str, Any]]:
    """p50/p99/max of the run's timing figures [ms] and its counts."""
    metrics: dict[str, dict[str, Any]] = {}
    if rows.size == 0:
        return metrics
    metrics["tick_jitter"] = latency_stats(np.abs(rows["jitter_ns"]) / 1e6, "ms")
    metrics["tick_compute"] = latency_stats(rows["compute_ns"] / 1e6, "ms")
    metrics["frame_wait"] = latency_stats(rows["wait_ns"] / 1e6, "ms")
    f2c = rows["feature_to_command_ns"]
    metrics["feature_to_command"] = latency_stats(f2c[f2c >= 0] / 1e6, "ms")
    for i, name in enumerate(STAGE_NAMES):
        col = rows["stage_ns"][:, i]
        metrics[f"stage_{name}"] = latency_stats(col[col >= 0] / 1e6, "ms")
    metrics["deadline_misses"] = {
        "value": int(np.count_nonzero(rows["miss_mask"])),
        "unit": "count",
    }
    metrics["overruns"] = {"value": int(np.count_nonzero(rows["missed"])), "unit": "count"}
    metrics["missed_cycles"] = {"value": int(rows["missed"].sum()), "unit": "count"}
    metrics["held_ticks"] = {"value": int(rows["held"].sum()), "unit": "count"}
    metrics["ticks"] = {"value": int(rows.size), "unit": "count"}
    return metrics


def _progress(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def write_report(run_dir: Path | str, out_dir: Path | str | None = None) -> dict[str, Any]:
    """Write ``latency.html``, PNG plots and ``latency.json`` for a run; return the metrics."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = Path(run_dir)
    out = Path(out_dir) if out_dir else run
    out.mkdir(parents=True, exist_ok=True)
    header, rows = read_run(run)
    long_run = rows.size > 50_000
    if long_run:
        _progress(f"report: {rows.size} ticks; computing statistics …")
    metrics = latency_metrics(rows)
    pngs: list[str] = []

    if rows.size:
        rate = float(header.get("rate_hz", 30.0))
        t_s = (rows["start_ns"] - rows["start_ns"][0]) / 1e9
        if long_run:
            _progress("report: plotting jitter histogram …")
        fig, ax = plt.subplots(figsize=(7, 3.5))
        ax.hist(rows["jitter_ns"] / 1e3, bins=100, color="#3465a4")
        ax.set_xlabel("tick start − scheduled start [µs]")
        ax.set_ylabel("ticks")
        ax.set_yscale("log")
        ax.set_title(f"Tick-start jitter ({rows.size} ticks at {rate:g} Hz)")
        fig.tight_layout()
        fig.savefig(out / "jitter_hist.png", dpi=100)
        plt.close(fig)
        pngs.append("jitter_hist.png")

        if long_run:
            _progress("report: plotting per-stage latency …")
        fig, ax = plt.subplots(figsize=(7, 3.5))
        data, labels = [], []
        for i, name in enumerate(STAGE_NAMES):
            col = rows["stage_ns"][:, i]
            col = col[col >= 0]
            if col.size:
                data.append(col / 1e3)
                labels.append(name)
        if data:
            ax.boxplot(
                data,
                tick_labels=labels,
                whis=(1, 99),
                showfliers=True,
                flierprops={"markersize": 2},
            )
        ax.set_yscale("log")
        ax.set_ylabel("duration [µs]")
        ax.set_title("Per-stage latency (whiskers p1–p99)")
        fig.tight_layout()
        fig.savefig(out / "stage_latency.png", dpi=100)
        plt.close(fig)
        pngs.append("stage_latency.png")

        if long_run:
            _progress("report: plotting compute and feature error …")
        fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
        ax1.plot(t_s, rows["compute_ns"] / 1e6, lw=0.6)
        ax1.set_ylabel("compute [ms]")
        ax1.set_title("Compute per tick and feature error")
        ax2.plot(t_s, rows["feature_error"], lw=0.8, color="#cc0000")
        ax2.set_ylabel("‖s* − s‖")
        ax2.set_xlabel("time [s]")
        fig.tight_layout()
        fig.savefig(out / "compute_error.png", dpi=100)
        plt.close(fig)
        pngs.append("compute_error.png")

    doc = {"run": str(run), "header": header, "metrics": metrics}
    (out / "latency.json").write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    _write_html(out / "latency.html", run, header, metrics, pngs)
    return metrics


def format_table(metrics: dict[str, dict[str, Any]]) -> str:
    lines = [f"  {'metric':<22} {'p50':>9} {'p99':>9} {'max':>9}  unit"]
    for name, m in metrics.items():
        if "value" in m:
            lines.append(f"  {name:<22} {m['value']:>29}  {m['unit']}")
        elif m.get("n"):
            lines.append(
                f"  {name:<22} {m['p50']:>9.3f} {m['p99']:>9.3f} {m['max']:>9.3f}  {m['unit']}"
            )
    return "\n".join(lines)


def _write_html(
    path: Path,
    run: Path,
    header: dict[str, Any],
    metrics: dict[str, dict[str, Any]],
    pngs: list[str],
) -> None:
    rows_html = []
    for name, m in metrics.items():
        if "value" in m:
            rows_html.append(
                f"<tr><td>{html.escape(name)}</td><td colspan=3>{m['value']}</td><td>{m['unit']}</td></tr>"
            )
        elif m.get("n"):
            rows_html.append(
                f"<tr><td>{html.escape(name)}</td><td>{m['p50']:.3f}</td><td>{m['p99']:.3f}</td>"
                f"<td>{m['max']:.3f}</td><td>{m['unit']}</td></tr>"
            )
    imgs = "\n".join(f'<p><img src="{p}" alt="{p}"></p>' for p in pngs)
    meta = html.escape(json.dumps({k: v for k, v in header.items() if k != "dtype"}, indent=1))
    path.write_text(
        f"""<!doctype html><html><head><meta charset="utf-8"><title>rtdom latency: {html.escape(run.name)}</title>
<style>body{{font-family:sans-serif;max-width:60em;margin:2em auto}}td,th{{padding:2px 10px;text-align:right}}
td:first-child{{text-align:left}}table{{border-collapse:collapse}}tr:nth-child(even){{background:#f0f0f0}}</style>
</head><body><h1>rtdom latency report</h1><p>run: <code>{html.escape(str(run))}</code></p>
<table><tr><th>metric</th><th>p50</th><th>p99</th><th>max</th><th>unit</th></tr>
{"".join(rows_html)}</table>{imgs}<h2>Run header</h2><pre>{meta}</pre></body></html>
""",
        encoding="utf-8",
    )
