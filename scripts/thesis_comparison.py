"""Tables 5.2, 5.3 and 5.6 of a report beside the values the thesis prints, as Markdown.

    .venv/bin/python scripts/thesis_comparison.py REPORT.json > tables.md

REPORT.json: `GET /experiments/{id}/report` (or `sanex report ID --format json`) of an
experiment with the autoencoder, pca and baseline variants; the thesis' values stand
beside its checkpoints 50, 100, 150 and 200 (—: the thesis prints none there). Ours: mean ± sample standard
deviation over the seeds (n). The thesis': mean ± variance, as its captions say ("Mean and
variance"), transcribed from the thesis' text (Tables 5.2, 5.3, 5.6; CoppeliaSim, so
absolute values differ from ours, which come from PyBullet).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

# The cells as the thesis prints them ("mean ± variance").
# Table 5.2: entropy (bits) per compressed dimension 1..5, per checkpoint. Dimension 5 after
# 50 episodes of Baseline - PCA reads 7.15 ± 0.003 in its row, 7.13 ± 0.005 in a stray line.
THESIS_5_2: dict[str, dict[int, list[str]]] = {
    "autoencoder": {
        50: ["9.15 ± 0.014", "9.40 ± 0.007", "8.93 ± 0.034", "8.98 ± 0.139", "9.52 ± 0.000"],
        100: ["9.31 ± 0.000", "9.51 ± 0.014", "8.90 ± 0.029", "9.23 ± 0.016", "9.55 ± 0.001"],
        150: ["9.37 ± 0.004", "9.46 ± 0.003", "8.87 ± 0.004", "9.06 ± 0.036", "9.49 ± 0.015"],
        200: ["9.32 ± 0.006", "9.42 ± 0.014", "8.86 ± 0.015", "9.05 ± 0.023", "9.45 ± 0.000"],
    },
    "pca": {
        50: ["9.12 ± 0.003", "8.05 ± 0.005", "8.28 ± 0.006", "8.08 ± 0.031", "8.02 ± 0.012"],
        100: ["9.20 ± 0.002", "8.22 ± 0.001", "8.44 ± 0.000", "8.05 ± 0.007", "8.13 ± 0.005"],
        150: ["9.24 ± 0.002", "8.28 ± 0.001", "8.52 ± 0.000", "8.09 ± 0.004", "8.17 ± 0.006"],
        200: ["9.28 ± 0.002", "8.35 ± 0.001", "8.44 ± 0.000", "8.15 ± 0.003", "8.17 ± 0.007"],
    },
    "baseline_ae": {
        50: ["5.49 ± 0.000", "6.62 ± 0.009", "6.02 ± 0.007", "6.69 ± 0.002", "8.55 ± 0.000"],
        100: ["5.67 ± 0.000", "6.68 ± 0.002", "5.92 ± 0.000", "6.72 ± 0.002", "8.68 ± 0.000"],
        150: ["5.74 ± 0.000", "6.73 ± 0.000", "5.93 ± 0.000", "6.82 ± 0.002", "8.74 ± 0.000"],
        200: ["5.74 ± 0.000", "6.77 ± 0.000", "5.95 ± 0.000", "6.87 ± 0.001", "8.80 ± 0.000"],
    },
    "baseline_pca": {
        50: ["8.80 ± 0.000", "7.01 ± 0.023", "7.39 ± 0.043", "6.86 ± 0.063", "7.15 ± 0.003"],
        100: ["8.86 ± 0.001", "6.94 ± 0.000", "7.42 ± 0.015", "6.88 ± 0.034", "7.17 ± 0.007"],
        150: ["8.88 ± 0.002", "6.95 ± 0.001", "7.40 ± 0.004", "6.87 ± 0.007", "7.16 ± 0.005"],
        200: ["8.90 ± 0.001", "6.97 ± 0.002", "7.37 ± 0.001", "6.89 ± 0.003", "7.21 ± 0.000"],
    },
}
LABELS_5_2 = {
    "autoencoder": "Autoencoder",
    "pca": "PCA",
    "baseline_ae": "Baseline - AE",
    "baseline_pca": "Baseline - PCA",
}

# Table 5.3: mean density, encoder kind -> data -> checkpoint.
THESIS_5_3: dict[str, dict[str, dict[int, str]]] = {
    "autoencoder": {
        "autoencoder": {
            50: "0.0695 ± 3.214E-05",
            100: "0.062 ± 8.509E-05",
            150: "0.0667 ± 7.118E-05",
            200: "0.069 ± 6.137E-05",
        },
        "pca": {50: "0.200 ± 1.155E-33", 100: "0.196 ± 0.00", 150: "0.192 ± 0.00", 200: "0.187 ± 0.00"},
        "baseline": {
            50: "0.236 ± 6.784E-05",
            100: "0.232 ± 1.240E-05",
            150: "0.230 ± 3.288E-06",
            200: "0.229 ± 4.054E-06",
        },
    },
    "pca": {
        "autoencoder": {
            50: "0.001 ± 1.735E-09",
            100: "0.001 ± 8.919E-09",
            150: "0.001 ± 9.991E-08",
            200: "0.001 ± 1.444E-06",
        },
        "pca": {50: "0.005 ± 5.773E-19", 100: "0.003 ± 4.513E-19", 150: "0.003 ± 3.411E-19", 200: "0.003 ± 2.948E-19"},
        "baseline": {
            50: "0.035 ± 1.861E-05",
            100: "0.0327 ± 4.940E-06",
            150: "0.0323 ± 4.783E-07",
            200: "0.032 ± 7.072E-08",
        },
    },
}
ABBREVIATIONS = {"autoencoder": "AE", "pca": "PCA", "baseline": "BL"}

# Table 5.6: reconstruction loss of the own encoder, variant -> checkpoint.
THESIS_5_6: dict[str, dict[int, str]] = {
    "autoencoder": {
        50: "0.096 ± 2.304E-05",
        100: "0.0927 ± 7.453E-06",
        150: "0.0983 ± 5.470E-05",
        200: "0.100 ± 0.000",
    },
    "pca": {50: "0.0377 ± 0.000", 100: "0.0375 ± 0.000", 150: "0.038 ± 0.000", 200: "0.0404 ± 0.000"},
}


def significant(value: float | None, digits: int = 3) -> str:
    return "n/a" if value is None else f"{value:#.{digits}g}".rstrip(".")


def ours(stat: dict[str, Any], index: int | None = None) -> str:
    pick = (lambda v: v) if index is None else (lambda v: None if v is None else v[index])
    mean, sd = pick(stat["mean"]), pick(stat["sd"])
    return f"{significant(mean)} ± {significant(sd)}" if sd is not None else f"{significant(mean)} (n = 1)"


def thesis(printed: str | None) -> str:
    return "—" if printed is None else printed


def table_5_2(report: dict[str, Any]) -> list[str]:
    rows = {r["checkpoint"]: r["cells"] for r in report["table_5_2"]["rows"]}
    keys = [k for k in LABELS_5_2 if any(k in cells for cells in rows.values())]
    head = " | ".join(f"{LABELS_5_2[k]}: ours | thesis" for k in keys)
    out = [f"| episodes | dim | {head} |", "|---|---|" + "---|---|" * len(keys)]
    for c in rows:
        dims = len(rows[c][keys[0]]["mean"])
        for j in range(dims):
            cells = []
            for k in keys:
                printed = THESIS_5_2.get(k, {}).get(c)
                cells += [ours(rows[c][k], j), thesis(printed[j] if printed and j < len(printed) else None)]
            out.append(f"| {c} | {j + 1} | " + " | ".join(cells) + " |")
    return out


def table_5_3(report: dict[str, Any]) -> list[str]:
    out = []
    for kind in ("autoencoder", "pca"):
        data = ["autoencoder", "pca", "baseline"]
        head = " | ".join(f"{ABBREVIATIONS[d]} on {ABBREVIATIONS[kind]}: ours | thesis" for d in data)
        out += ["", f"| episodes | {head} |", "|---|" + "---|---|" * len(data)]
        for row in report["table_5_3"]["rows"]:
            c = row["checkpoint"]
            by = {(cell["data"], cell["encoder"]): cell for cell in row["cells"]}
            cells = []
            for d in data:
                cell = by.get((d, kind))
                cells += [ours(cell) if cell else "—", thesis(THESIS_5_3[kind][d].get(c))]
            out.append(f"| {c} | " + " | ".join(cells) + " |")
    return out


def table_5_6(report: dict[str, Any]) -> list[str]:
    columns = [col["key"] for col in report["table_5_6"]["columns"]]
    out = [
        "| episodes | " + " | ".join(f"{k}: ours | thesis" for k in columns) + " |",
        "|---|" + "---|---|" * len(columns),
    ]
    for row in report["table_5_6"]["rows"]:
        c = row["checkpoint"]
        cells = []
        for k in columns:
            cells += [ours(row["cells"][k]), thesis(THESIS_5_6.get(k, {}).get(c))]
        out.append(f"| {c} | " + " | ".join(cells) + " |")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("report", type=Path, help="a report's JSON")
    args = parser.parse_args(argv)
    try:
        report = json.loads(args.report.read_text())
    except (OSError, ValueError) as exc:
        parser.exit(2, f"report: cannot read {args.report}: {exc}\n")
    lines = ["### Table 5.2: entropy per compressed dimension (bits)", "", *table_5_2(report), ""]
    lines += ["### Table 5.3: mean density", *table_5_3(report), ""]
    lines += ["### Table 5.6: reconstruction MSE of the own encoder", "", *table_5_6(report)]
    sys.stdout.write("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
