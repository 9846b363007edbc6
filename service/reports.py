"""Rendering of an experiment report (``evaluation.report.evaluate_experiment``): GitHub Markdown,
self-contained HTML, and the thesis' figures as PNGs (matplotlib, Agg canvas, no pyplot state).

Figures: "end_effector" (Fig. 5.4), "latent_density" (Fig. 5.5), "joint_positions"
(Figs. B.1-B.3), "autoencoder_loss" (Fig. 5.7); and "sweep" (each measure against each swept
value, a band over the seeds) for an experiment with a grid.
"""

from __future__ import annotations

import base64
import html
import io
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from mpl_toolkits.mplot3d import Axes3D  # noqa: F401  (registers the "3d" projection)

from engine.config import JOINT_LIMITS_DEG, N_JOINTS
from engine.density import gaussian_kde_log_density
from engine.variants import LABELS
from evaluation.models import Comparison, Report, SweepSection, SweepStat
from evaluation.report import FigureInputs

FIGURE_NAMES: tuple[str, ...] = ("end_effector", "latent_density", "joint_positions", "autoencoder_loss")
SWEEP_FIGURE = "sweep"  # only an experiment with a grid has it
FIGURE_CAPTIONS = {
    "end_effector": "Fig. 5.4: end-effector positions (x, y, z in m) of one run per variant (rows) "
    "over the episodes up to each checkpoint (columns), coloured by episode.",
    "latent_density": "Fig. 5.5: KDE density of compressed dimension 3 at the last checkpoint, per variant "
    "under its own encoder (novelty variants) or a fitted one; ticks mark the data.",
    "joint_positions": "Figs. B.1-B.3: positions of joints 2-6 (deg) over the decision steps of one run per variant; "
    "dashed lines are the joint limits.",
    "autoencoder_loss": "Fig. 5.7: per-epoch loss of the autoencoder training after episodes 1, 2 and the last "
    "checkpoint, mean (line) and standard deviation (band) over seeds.",
    SWEEP_FIGURE: "Sweep: each measure (columns) against each value of each swept field (rows) at the last "
    "checkpoint, per variant: mean (line) and sample standard deviation (band) over the runs at a value.",
}


def figure_names(spec: dict[str, Any]) -> tuple[str, ...]:
    """The figures of an experiment of this specification: the thesis', and the sweep's with a grid."""
    return (*FIGURE_NAMES, SWEEP_FIGURE) if spec.get("grid") else FIGURE_NAMES


MEASURE_LABELS = {
    "joint_grid_cells": "joint cells (4/joint)",
    "ee_voxels": "EE voxels (5 cm)",
    "knn_entropy": "k-NN entropy (nats)",
    "mean_abs_action_deg_s": "mean |a| (deg/s)",
    "acceleration_jumps": "max accel. jump (rad/s²)",
    "peak_jerk": "peak jerk (rad/s³)",
    "entropy": "entropy, mean over dims (bits)",
    "mean_density": "mean density (Eq. 5.2)",
    "reconstruction_mse": "reconstruction MSE (Eq. 5.3)",
}
MAX_SCATTER_POINTS = 4000  # per end-effector panel, evenly subsampled
LATENT_DIMENSION = 2  # Fig. 5.5 shows the third compressed dimension
JOINTS_SHOWN = (1, 2, 3, 4, 5)  # joints 2-6 (Figs. B.1-B.3)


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
    if report.sweep is not None:
        tables += _sweep_tables(report.sweep)
    return tables


def format_sweep_stat(stat: SweepStat) -> str:
    """mean ± sample sd (n) over the runs at a swept value; "n/a" where not available."""
    return f"{format_number(stat.mean)} ± {format_variance(stat.sd)} (n={stat.n})"


def format_value(value: Any) -> str:
    """A swept value as its JSON says it (true, 0.25, "lean", [0, 0.1, ...])."""
    return json.dumps(value)


def _point(point: dict[str, Any]) -> str:
    return ", ".join(f"{k} = {format_value(v)}" for k, v in point.items()) or "the config itself"


def _sweep_tables(sweep: SweepSection) -> list[_Table]:
    tables = []
    for swept in sweep.fields:
        rows = []
        for curve in (c for c in sweep.curves if c.field == swept):
            for point in curve.points:
                rows.append(
                    [_Cell(LABELS.get(curve.variant, curve.variant)), _Cell(format_value(point.value))]
                    + [_Cell(format_sweep_stat(point.measures[m])) for m in sweep.measures]
                )
        tables.append(
            _Table(
                f"Sweep of {swept} after {_episodes(sweep.checkpoint)}",
                ["Variant", swept] + [MEASURE_LABELS[m] for m in sweep.measures],
                rows,
                f"Mean ± sample standard deviation (n runs) at each value of {swept} ({sweep.mode}: "
                f"{sweep.choices['members']}).",
                [] if tables else [f"{k}: {v}" for k, v in sweep.choices.items() if k != "members"],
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
    if report.sweep is not None:
        lines.append(
            f"A sweep of {', '.join(report.sweep.fields)} ({report.sweep.mode}): the thesis' tables are of the runs "
            f"at grid point {_point(report.sweep.reference_point)}; the sweep's tables of every run."
        )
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
    names = [n for n in (*FIGURE_NAMES, SWEEP_FIGURE) if n in figures]
    names += [n for n in figures if n not in names]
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


# ----------------------------------------------------------------------------- figures


def _png(fig: Figure) -> bytes:
    FigureCanvasAgg(fig)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90)
    return buffer.getvalue()


def _placeholder(title: str, message: str) -> bytes:
    fig = Figure(figsize=(6, 2.5))
    ax = fig.add_subplot()
    ax.axis("off")
    ax.set_title(title)
    ax.text(0.5, 0.5, message, ha="center", va="center", transform=ax.transAxes)
    return _png(fig)


def _subsample(n: int, limit: int) -> np.ndarray:
    return np.arange(n) if n <= limit else np.unique(np.linspace(0, n - 1, limit).astype(np.int64))


def _end_effector_figure(inputs: FigureInputs) -> bytes:
    shown, checkpoints = inputs.first_runs, inputs.checkpoints
    rows, cols = len(shown), len(checkpoints)
    height = 2.8 * rows + 0.6
    fig = Figure(figsize=(3.2 * cols, height))
    fig.subplots_adjust(left=0.02, right=0.94, bottom=0.02, top=1 - 0.6 / height, wspace=0.15, hspace=0.2)
    points = [run.ee[: run.rows(max(checkpoints))] for run in shown.values()]
    allp = np.concatenate(points) if points else np.zeros((1, 3))
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    pad = np.maximum(0.05 * (hi - lo), 1e-3)
    for i, (variant, run) in enumerate(shown.items()):
        for j, c in enumerate(checkpoints):
            ax = fig.add_subplot(rows, cols, i * cols + j + 1, projection="3d")
            k = run.rows(c)
            idx = _subsample(k, MAX_SCATTER_POINTS)
            p = run.ee[idx]
            ax.scatter(
                p[:, 0], p[:, 1], p[:, 2], c=run.episode[idx], cmap="viridis", s=2, vmin=0, vmax=max(checkpoints) - 1
            )
            ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
            ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
            ax.set_zlim(lo[2] - pad[2], hi[2] + pad[2])
            ax.set_title(f"{LABELS.get(variant, variant)} (seed {run.seed}), {c} ep.", fontsize=8)
            ax.tick_params(labelsize=6)
            ax.set_xlabel("x", fontsize=7)
            ax.set_ylabel("y", fontsize=7)
            ax.set_zlabel("z", fontsize=7)
    fig.suptitle("End-effector positions (Fig. 5.4)")
    return _png(fig)


def _latent_density_figure(inputs: FigureInputs) -> bytes:
    c = max(inputs.checkpoints)
    columns = inputs.latent
    n = len(columns)
    ncols = min(4, n)
    nrows = -(-n // ncols)
    fig = Figure(figsize=(3.6 * ncols, 2.8 * nrows))
    for i, col in enumerate(columns):
        ax = fig.add_subplot(nrows, ncols, i + 1)
        codes = col.codes
        dim = min(LATENT_DIMENSION, codes.shape[1] - 1)
        x = codes[:, dim]
        h = col.bandwidth
        grid = np.linspace(x.min() - 3 * h, x.max() + 3 * h, 400)
        density = np.exp(gaussian_kde_log_density(grid[:, None], x[:, None], h))
        ax.plot(grid, density, color="tab:blue")
        ax.plot(x, np.full_like(x, -0.04 * density.max()), "|", color="k", markersize=6, alpha=0.5)
        ax.set_title(f"{col.column.label} (seed {col.seed})", fontsize=9)
        ax.set_xlabel(f"compressed dimension {dim + 1}", fontsize=8)
        ax.set_ylabel("density", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.suptitle(f"Density of the compressed representation after {c} episodes (Fig. 5.5)")
    fig.tight_layout()
    return _png(fig)


def _joint_positions_figure(inputs: FigureInputs) -> bytes:
    shown = inputs.first_runs
    c = max(inputs.checkpoints)
    rows, cols = len(JOINTS_SHOWN), len(shown)
    fig = Figure(figsize=(3.6 * cols, 1.8 * rows))
    for j, (variant, run) in enumerate(shown.items()):
        q = np.degrees(run.pairs[: run.rows(c), :N_JOINTS])
        steps = np.arange(len(q))
        for i, joint in enumerate(JOINTS_SHOWN):
            ax = fig.add_subplot(rows, cols, i * cols + j + 1)
            ax.plot(steps, q[:, joint], linewidth=0.7)
            limit = JOINT_LIMITS_DEG[joint]
            ax.axhline(limit, color="grey", linestyle="--", linewidth=0.6)
            ax.axhline(-limit, color="grey", linestyle="--", linewidth=0.6)
            ax.tick_params(labelsize=6)
            if i == 0:
                ax.set_title(f"{LABELS.get(variant, variant)} (seed {run.seed})", fontsize=9)
            if j == 0:
                ax.set_ylabel(f"joint {joint + 1} (deg)", fontsize=8)
            if i == rows - 1:
                ax.set_xlabel("decision step", fontsize=8)
    fig.suptitle(f"Joint positions over {c} episodes (Figs. B.1-B.3)")
    fig.tight_layout()
    return _png(fig)


def _loss_episodes(checkpoints: list[int]) -> list[int]:
    out: list[int] = []
    for e in (1, 2, max(checkpoints)):
        if e <= max(checkpoints) and e not in out:
            out.append(e)
    return out


def _autoencoder_loss_figure(inputs: FigureInputs) -> bytes:
    ae_runs = inputs.autoencoder_runs
    if not ae_runs:
        return _placeholder(
            "Autoencoder loss (Fig. 5.7)", "no autoencoder runs with training losses in this experiment"
        )
    episodes = _loss_episodes(inputs.checkpoints)
    fig = Figure(figsize=(3.6 * len(episodes), 3.0))
    for i, e in enumerate(episodes):
        ax = fig.add_subplot(1, len(episodes), i + 1)
        curves = [r.train_losses[e - 1] for r in ae_runs if (e - 1) in r.train_losses]
        length = min((len(cv) for cv in curves), default=0)
        if not curves or not length:
            ax.text(0.5, 0.5, "no losses", ha="center", va="center", transform=ax.transAxes)
        else:
            losses = np.array([cv[:length] for cv in curves], dtype=np.float64)
            epochs = np.arange(1, length + 1)
            mean = losses.mean(axis=0)
            ax.plot(epochs, mean, color="tab:red", label=f"mean of {len(curves)} seed(s)")
            if len(curves) > 1:
                std = losses.std(axis=0, ddof=1)
                ax.fill_between(epochs, mean - std, mean + std, color="tab:red", alpha=0.25, label="± std")
            ax.legend(fontsize=7)
        ax.set_title(f"after episode {e}", fontsize=9)
        ax.set_xlabel("epoch", fontsize=8)
        ax.set_ylabel("MSE loss", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.suptitle("Autoencoder training loss (Fig. 5.7)")
    fig.tight_layout()
    return _png(fig)


def _sweep_figure(sweep: SweepSection) -> bytes:
    """A panel per (swept field, measure): per variant the mean over the runs at each value and a
    band of ± one sample standard deviation. Numbers are placed by value, other values
    (booleans, choices) evenly in their order."""
    rows, cols = len(sweep.fields), len(sweep.measures)
    fig = Figure(figsize=(2.8 * cols, 2.3 * rows + 0.6))
    for i, swept in enumerate(sweep.fields):
        curves = [c for c in sweep.curves if c.field == swept]
        for j, measure in enumerate(sweep.measures):
            ax = fig.add_subplot(rows, cols, i * cols + j + 1)
            for k, curve in enumerate(curves):
                values = [p.value for p in curve.points]
                numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
                x = np.array(values if numeric else range(len(values)), dtype=np.float64)
                stats = [p.measures[measure] for p in curve.points]
                mean = np.array([np.nan if s.mean is None else s.mean for s in stats], dtype=np.float64)
                sd = np.array([np.nan if s.sd is None else s.sd for s in stats], dtype=np.float64)
                color = f"C{k}"
                ax.plot(x, mean, marker="o", markersize=3, color=color, label=LABELS.get(curve.variant, curve.variant))
                ax.fill_between(x, mean - sd, mean + sd, color=color, alpha=0.2)
                if not numeric:
                    ax.set_xticks(x, [format_value(v) for v in values])
            ax.tick_params(labelsize=6)
            if i == 0:
                ax.set_title(MEASURE_LABELS[measure], fontsize=8)
            if j == 0:
                ax.set_ylabel(swept, fontsize=8)
                ax.legend(fontsize=6)
    fig.suptitle(f"Sweep after {_episodes(sweep.checkpoint)} ({sweep.mode}): mean ± sd over the runs at each value")
    fig.tight_layout()
    return _png(fig)


def figures(inputs: FigureInputs) -> dict[str, bytes]:
    """The four figures as PNG bytes, keyed by FIGURE_NAMES (a placeholder image where the
    experiment lacks what a figure needs, e.g. no autoencoder run for Fig. 5.7), and the
    sweep's (SWEEP_FIGURE) for an experiment with a grid."""
    out = {
        "end_effector": _end_effector_figure(inputs),
        "latent_density": _latent_density_figure(inputs),
        "joint_positions": _joint_positions_figure(inputs),
        "autoencoder_loss": _autoencoder_loss_figure(inputs),
    }
    if inputs.sweep is not None:
        out[SWEEP_FIGURE] = _sweep_figure(inputs.sweep)
    return out
