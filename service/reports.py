"""Rendering of an experiment report (``evaluation.report.evaluate_experiment``): GitHub Markdown,
and self-contained HTML with the figures of service/figures.py inline.
"""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from engine.variants import LABELS
from evaluation.models import Comparison, Report
from service.figures import FIGURE_CAPTIONS, FIGURE_NAMES

MEASURE_LABELS = {
    "joint_grid_cells": "joint cells (4/joint)",
    "ee_voxels": "EE voxels (5 cm)",
    "knn_entropy": "k-NN entropy (nats)",
    "mean_abs_action_deg_s": "mean |a| (deg/s)",
    "acceleration_jumps": "max accel. jump (rad/s²)",
    "peak_jerk": "peak jerk (rad/s³)",
}


# ----------------------------------------------------------------------------- formatting


def format_number(x: Any) -> str:
    """4 significant digits; "n/a" for a value that is not available."""
    if x is None:
        return "n/a"
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    return f"{float(x):.4g}"


def format_variance(v: Any) -> str:
    return "n/a" if v is None else f"{float(v):.3g}"


def format_stat(mean: Any, variance: Any) -> str:
    """mean ± sample variance over seeds; "n/a" where not available (one seed)."""
    return f"{format_number(mean)} ± {format_variance(variance)}"


@dataclass
class _Cell:
    text: str
    bold: bool = False


@dataclass
class _Table:
    title: str
    header: list[str]
    rows: list[list[_Cell]]
    caption: str = ""
    notes: list[str] = field(default_factory=list)


def _bold_best(cells: list[_Cell], means: list[Any], highest: bool) -> list[_Cell]:
    values = [m for m in means if m is not None]
    if len(values) > 1:
        best = max(values) if highest else min(values)
        for cell, m in zip(cells, means, strict=False):
            cell.bold = m is not None and m == best
    return cells


def _tables(report: Report) -> list[_Table]:
    tables: list[_Table] = []

    t52 = report.table_5_2
    rows = []
    for row in t52.rows:
        dims = max((len(cell.mean) for cell in row.cells.values() if cell.mean is not None), default=0)
        for d in range(dims):
            cells, means = [], []
            for col in t52.columns:
                cell = row.cells[col.key]
                mean = None if cell.mean is None else cell.mean[d]
                var = None if cell.variance is None else cell.variance[d]
                cells.append(_Cell(format_stat(mean, var)))
                means.append(mean)
            rows.append([_Cell(str(row.checkpoint)), _Cell(str(d + 1))] + _bold_best(cells, means, highest=True))
    tables.append(
        _Table(
            f"Table 5.2 — {t52.title} (Eq. {t52.equation})",
            ["Episodes", "Dimension"] + [c.label for c in t52.columns],
            rows,
            "Mean ± variance over seeds of the entropy (1000 bins over each dimension's own range). "
            "Novelty data on its own encoder; other data on an encoder of that kind fitted on it. "
            "Best (highest) in bold.",
        )
    )

    t53 = report.table_5_3
    for kind in t53.encoder_kinds:
        labels: list[str] = []
        sources: dict[str, str] = {}
        rows = []
        for row in t53.rows:
            cross = [c for c in row.cells if c.encoder == kind]
            labels = [c.label for c in cross]
            for c in cross:
                sources.setdefault(c.label, c.encoder_source)
            body = [_Cell(format_stat(c.mean, c.variance)) for c in cross]
            rows.append([_Cell(str(row.checkpoint))] + _bold_best(body, [c.mean for c in cross], highest=False))
        name = "autoencoder" if kind == "autoencoder" else "PCA"
        tables.append(
            _Table(
                f"Table 5.3 ({name}) — {t53.title} under the {name} (Eq. {t53.equation})",
                ["Episodes"] + labels,
                rows,
                "Mean ± variance over seeds of the mean KDE density (bandwidth 0.5) of the codes. "
                "Best (lowest) in bold.",
                [f"{label}: {source}" for label, source in sources.items()],
            )
        )

    t56 = report.table_5_6
    rows = []
    for row in t56.rows:
        stats = [row.cells[c.key] for c in t56.columns]
        body = [_Cell(format_stat(c.mean, c.variance)) for c in stats]
        rows.append([_Cell(str(row.checkpoint))] + _bold_best(body, [c.mean for c in stats], highest=False))
    tables.append(
        _Table(
            f"Table 5.6 — {t56.title} (Eq. {t56.equation})",
            ["Episodes"] + [c.label for c in t56.columns],
            rows,
            "Mean ± variance over seeds of the reconstruction MSE of each novelty variant's own encoder on its data. "
            "Best (lowest) in bold." + ("" if t56.columns else " No novelty variant in this experiment."),
        )
    )

    shared = report.shared_encoder
    rows = []
    dims = 0
    for row in shared.rows:
        for variant, cell in row.cells.items():
            h = cell.entropy_shared_range
            dims = max(dims, len(h.mean) if h.mean is not None else 0)
            body = [
                _Cell(format_stat(None if h.mean is None else h.mean[d], None if h.variance is None else h.variance[d]))
                for d in range(len(h.mean or []))
            ]
            density = cell.mean_density
            rows.append(
                [_Cell(str(row.checkpoint)), _Cell(LABELS.get(variant, variant))]
                + body
                + [_Cell(format_stat(density.mean, density.variance))]
            )
    tables.append(
        _Table(
            f"Shared encoder — {shared.title}",
            ["Episodes", "Variant"] + [f"H dim {d + 1}" for d in range(dims)] + ["Mean density"],
            rows,
            "Every run encoded by one PCA fitted on all runs' data up to the checkpoint; entropy on fixed bins over "
            "the min..max of all runs' codes, so the columns compare variants directly.",
        )
    )

    cov = report.coverage
    measures = cov.measures
    for row in cov.rows:
        c = row.checkpoint
        body = []
        for variant, per_measure in row.variants.items():
            cells = [_Cell(format_stat(s.mean, s.variance)) for s in (getattr(per_measure, m) for m in measures)]
            body.append([_Cell(LABELS.get(variant, variant))] + cells)
        best = "; ".join(
            f"{MEASURE_LABELS[m]}: {', '.join(LABELS.get(v, v) for v in vs) or 'n/a'}" for m, vs in row.best
        )
        tables.append(
            _Table(
                f"Coverage after {_episodes(c)}",
                ["Variant"] + [MEASURE_LABELS[m] for m in measures],
                body,
                "Encoder-independent measures, mean ± variance over seeds.",
                [f"Explores most — {best}"],
            )
        )
        if row.vs_baseline:
            body = []
            for variant, comps in row.vs_baseline.items():
                body.append(
                    [_Cell(f"{LABELS.get(variant, variant)} − Baseline")]
                    + [_Cell(_format_comparison(getattr(comps, m))) for m in measures]
                )
            tables.append(
                _Table(
                    f"Coverage after {_episodes(c)}: each variant against the baseline",
                    ["Comparison"] + [MEASURE_LABELS[m] for m in measures],
                    body,
                    f"Difference of means (verdict: beyond {cov.spread_factor:g} × pooled standard deviation of the "
                    "seeds, or within that spread; n/a with one seed).",
                )
            )
        if row.vs_controls:
            explore = cov.exploration_measures
            body = []
            for variant, controls in row.vs_controls.items():
                for ctrl, comp in controls.items():
                    speed = comp.mean_abs_action_deg_s
                    body.append(
                        [_Cell(f"{LABELS.get(variant, variant)} − {LABELS.get(ctrl, ctrl)}")]
                        + [_Cell(_format_comparison(getattr(comp.measures, m))) for m in explore]
                        + [_Cell(f"{format_number(speed.variant)} vs {format_number(speed.control)}")]
                    )
            tables.append(
                _Table(
                    f"Coverage after {_episodes(c)}: smarter or only faster?",
                    ["Comparison"] + [MEASURE_LABELS[m] for m in explore] + ["mean |a| (deg/s)"],
                    body,
                    "Novelty variants against the uniform and max-speed controls, with both mean |a| beside.",
                )
            )
    return tables


def _episodes(c: int) -> str:
    return f"{c} episode" if c == 1 else f"{c} episodes"


def _format_comparison(comp: Comparison) -> str:
    if comp.difference is None:
        return "n/a"
    return f"{comp.difference:+.4g} ({comp.verdict or 'spread n/a'})"


def _preamble(report: Report) -> tuple[str, list[str]]:
    seeds = ", ".join(
        f"{LABELS.get(v, v)} ({len(s)} seed{'s' if len(s) != 1 else ''})" for v, s in report.seeds.items()
    )
    lines = [
        f"Metrics version {report.metrics_version}; checkpoints (episodes): "
        f"{', '.join(str(c) for c in report.checkpoints)}; variants: {seeds}.",
    ]
    choices = [f"{k}: {v}" for k, v in report.choices.items()]
    return " ".join(lines), choices


# ----------------------------------------------------------------------------- Markdown / HTML


def _md_escape(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def render_markdown(report: Report) -> str:
    """The report's tables in GitHub Markdown: mean ± variance, "n/a" where not available."""
    intro, choices = _preamble(report)
    out = ["# Experiment report", "", intro, "", "Choices:", ""] + [f"- {c}" for c in choices] + [""]
    for table in _tables(report):
        out += [f"## {table.title}", ""]
        if table.caption:
            out += [table.caption, ""]
        out.append("| " + " | ".join(_md_escape(h) for h in table.header) + " |")
        out.append("|" + "|".join("---" for _ in table.header) + "|")
        for row in table.rows:
            out.append(
                "| " + " | ".join(f"**{_md_escape(c.text)}**" if c.bold else _md_escape(c.text) for c in row) + " |"
            )
        out.append("")
        for note in table.notes:
            out += [f"- {note}"]
        if table.notes:
            out.append("")
    return "\n".join(out)


_CSS = """
body { font-family: system-ui, sans-serif; margin: 2em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.9em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: right; }
th { background: #eee; } td:first-child, th:first-child { text-align: left; }
figure { margin: 1em 0 2em; } img { max-width: 100%; }
figcaption, .caption { color: #555; font-size: 0.9em; }
"""


def render_html(report: Report, figures: dict[str, bytes], name: str | None = None) -> str:
    """A self-contained HTML page: the tables of render_markdown and every figure inline (base64 PNG),
    headed by the experiment's ``name`` (as text, whatever it holds)."""
    e = html.escape
    intro, choices = _preamble(report)
    named = f": {name}" if name else ""
    out = [
        "<!DOCTYPE html>",
        '<html lang="en">',
        "<head>",
        '<meta charset="utf-8">',
        f"<title>sanex experiment report{e(named)}</title>",
        f"<style>{_CSS}</style>",
        "</head>",
        "<body>",
        f"<h1>Experiment report{e(named)}</h1>",
        f"<p>{e(intro)}</p>",
        "<ul>",
    ]
    out += [f"<li>{e(c)}</li>" for c in choices] + ["</ul>"]
    for table in _tables(report):
        out.append(f"<h2>{e(table.title)}</h2>")
        if table.caption:
            out.append(f'<p class="caption">{e(table.caption)}</p>')
        out.append("<table>")
        out.append("<thead><tr>" + "".join(f"<th>{e(h)}</th>" for h in table.header) + "</tr></thead>")
        out.append("<tbody>")
        for row in table.rows:
            out.append(
                "<tr>"
                + "".join(f"<td><b>{e(c.text)}</b></td>" if c.bold else f"<td>{e(c.text)}</td>" for c in row)
                + "</tr>"
            )
        out.append("</tbody></table>")
        if table.notes:
            out.append("<ul>" + "".join(f"<li>{e(n)}</li>" for n in table.notes) + "</ul>")
    names = [n for n in FIGURE_NAMES if n in figures] + [n for n in figures if n not in FIGURE_NAMES]
    if names:
        out.append("<h2>Figures</h2>")
    for name in names:
        caption = FIGURE_CAPTIONS.get(name, name)
        data = base64.b64encode(figures[name]).decode("ascii")
        out.append(
            f'<figure id="{e(name)}"><img src="data:image/png;base64,{data}" alt="{e(caption)}">'
            f"<figcaption>{e(caption)}</figcaption></figure>"
        )
    out += ["</body>", "</html>", ""]
    return "\n".join(out)
