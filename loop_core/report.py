"""Reports of evaluation results: the paper's tables (Markdown, LaTeX, CSV), precision/recall
figures (PNG) and JSON.

Everything takes plain result dicts as returned by :func:`loop_core.evaluation.evaluate`, keyed
by method name (``{"SIFT": result, "LOOP_10": result}``); dict order is column order.

* :func:`metrics_table` builds the layout of the paper's tables 1 and 2: one row per object
  (Untextured objects, the ``Untextured`` group row, Textured objects, the ``Textured`` row, then
  ``global``; without textured flags, the objects then ``global``), one column block per metric
  (Precision, Recall, FScore, IOU, OIOU by default), one column per method; the best value of each
  row within each block is bold (ties: all of them; only when at least two methods have a value).
* :func:`map_table` builds table 3: one row per model, one column per scene (Simple, Hard,
  Overall), the best of each column bold.
* :func:`to_markdown`, :func:`to_latex` (booktabs), :func:`to_csv` render either table as a
  string; :func:`read_csv` parses the CSV back (full float precision: a lossless round trip).
* :func:`plot_pr_methods` / :func:`plot_pr_parts` draw the paper's precision/recall figure
  panels on a matplotlib ``Axes``; :func:`pr_figure_methods` / :func:`pr_figure_parts` make a
  whole figure, :func:`pr_figure_paper` the paper's full grid (scenes x {models, parts});
  :func:`figure_png` renders a figure (Agg, no display needed).
* Writers (atomic, through :mod:`loop_core.io`): :func:`write_text`, :func:`write_figure`,
  :func:`write_json`, and :func:`write_report` for the whole set.

``None`` values (undefined metrics, see ``loop_core.evaluation``) print as ``-`` in Markdown and
LaTeX and as an empty cell in CSV.
"""

from __future__ import annotations

import csv
import io as _io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from loop_core.io import atomic_write_bytes, atomic_write_text, json_default

DEFAULT_METRICS = ("precision", "recall", "fscore", "iou", "oiou")
METRIC_LABELS = {"precision": "Precision", "recall": "Recall", "fscore": "FScore", "iou": "IOU",
                 "oiou": "OIOU", "oiou_raw": "OIOU raw", "ap": "AP"}
MAP_COLUMNS = ("Simple", "Hard", "Overall")
MISSING = "-"


# --------------------------------------------------------------------------- table model


@dataclass(frozen=True)
class Column:
    """One value column: ``key`` (CSV header, e.g. ``"precision:SIFT"``), ``label`` (plain text),
    ``latex`` (LaTeX source for the header cell)."""

    key: str
    label: str
    latex: str


@dataclass(frozen=True)
class Block:
    """A group of columns under one header (a metric); ``label`` empty for a flat table."""

    key: str
    label: str
    columns: tuple[Column, ...]


@dataclass
class Row:
    """One table row: ``kind`` is ``"class"`` (an object), ``"group"`` (a mean row) or
    ``"model"``; ``values`` and ``bold`` run over every column of every block, in order."""

    key: str
    label: str
    kind: str
    values: list[float | None]
    bold: list[bool] = field(default_factory=list)


@dataclass
class Table:
    """A renderable table: ``corner`` heads the row labels (``"Index"``); ``sub_corner`` heads
    them on the second header line (``"Method"``) of a table with labelled blocks."""

    corner: str
    sub_corner: str
    blocks: list[Block]
    rows: list[Row]
    row_latex: dict[str, str] = field(default_factory=dict)  # LaTeX source per row key

    @property
    def columns(self) -> list[Column]:
        return [c for b in self.blocks for c in b.columns]

    @property
    def has_block_labels(self) -> bool:
        return any(b.label for b in self.blocks)


def latex_escape(text: str) -> str:
    """Escape LaTeX's special characters in plain text (``glue_2`` -> ``glue\\_2``)."""
    out = []
    for ch in str(text):
        if ch == "\\":
            out.append(r"\textbackslash{}")
        elif ch in "&%$#_{}":
            out.append("\\" + ch)
        elif ch == "~":
            out.append(r"\textasciitilde{}")
        elif ch == "^":
            out.append(r"\textasciicircum{}")
        else:
            out.append(ch)
    return "".join(out)


def _best_mask(values: Sequence[float | None], at_least: int = 2) -> list[bool]:
    """True at the maximum of the defined values (all of them on a tie)."""
    defined = [v for v in values if v is not None]
    if len(defined) < at_least:
        return [False] * len(values)
    top = max(defined)
    return [v is not None and v == top for v in values]


def _class_order(result: Mapping) -> list[tuple[str, str, object]]:
    """Rows of the paper's layout for one result: (kind, label, class index or group name)."""
    per_class = result["per_class"]
    flags = [c.get("textured") for c in per_class]
    rows: list[tuple[str, str, object]] = []
    groups = result.get("groups", {})
    if all(f is not None for f in flags) and "Untextured" in groups and "Textured" in groups:
        for name, flag in (("Untextured", False), ("Textured", True)):
            members = [("class", per_class[c]["name"], c) for c in range(len(per_class))
                       if bool(flags[c]) == flag]
            if members:  # no row for an empty group
                rows += members + [("group", name, name)]
    else:
        rows += [("class", c["name"], i) for i, c in enumerate(per_class)]
    rows.append(("group", "global", "global"))
    return rows


def _check_results(results: Mapping[str, Mapping]) -> list[str]:
    if not isinstance(results, Mapping) or not results:
        raise ValueError("results must be a non-empty dict {method name: evaluate(...) result}")
    methods = list(results)
    names = None
    for m in methods:
        r = results[m]
        if not isinstance(r, Mapping) or "per_class" not in r:
            raise ValueError(f"results[{m!r}] is not a result of loop_core.evaluation.evaluate "
                             f"(no 'per_class' key)")
        these = [c["name"] for c in r["per_class"]]
        if names is None:
            names, first = these, m
        elif these != names:
            raise ValueError(f"results[{m!r}] has classes {these} but results[{first!r}] has "
                             f"{names}; evaluate every method on the same class table")
    return methods


def metrics_table(results: Mapping[str, Mapping], metrics: Sequence[str] = DEFAULT_METRICS,
                  method_labels: Mapping[str, str] | None = None) -> Table:
    """The paper's table 1/2 layout from ``{method: result}``.

    :param metrics: blocks, in order; any of ``precision recall fscore iou oiou oiou_raw ap``.
    :param method_labels: LaTeX source per method for the LaTeX header (e.g.
        ``{"LOOP_10": r"$\\mathrm{LOOP}_{10}$"}``); other methods get their escaped name.
    """
    methods = _check_results(results)
    unknown = [m for m in metrics if m not in METRIC_LABELS]
    if unknown:
        raise ValueError(f"unknown metric(s) {unknown}; choose from {list(METRIC_LABELS)}")
    method_labels = dict(method_labels or {})
    blocks = [Block(m, METRIC_LABELS[m], tuple(
        Column(f"{m}:{meth}", meth, method_labels.get(meth, latex_escape(meth)))
        for meth in methods)) for m in metrics]
    layout = _class_order(results[methods[0]])
    rows = []
    for kind, label, ref in layout:
        values, bold = [], []
        for metric in metrics:
            vals = []
            for meth in methods:
                r = results[meth]
                src = r["per_class"][ref] if kind == "class" else r["groups"].get(ref, {})
                v = src.get(metric)
                vals.append(None if v is None else float(v))
            values += vals
            bold += _best_mask(vals)
        rows.append(Row(str(ref) if kind == "group" else label, label, kind, values, bold))
    return Table("Index", "Method", blocks, rows)


def map_table(results: Mapping[str, Mapping[str, Mapping | float | None]],
              columns: Sequence[str] = MAP_COLUMNS,
              model_labels: Mapping[str, str] | None = None) -> Table:
    """The paper's table 3: mAP per model (rows) and scene (columns).

    :param results: ``{model: {scene: result or mAP}}``; a scene missing for a model prints
        ``-``. A result dict contributes its ``"mAP"``.
    :param columns: scene names, in order (default Simple, Hard, Overall).
    :param model_labels: LaTeX source per model for the row labels.
    """
    if not isinstance(results, Mapping) or not results:
        raise ValueError("results must be a non-empty dict {model: {scene: result or mAP}}")
    model_labels = dict(model_labels or {})
    block = Block("mAP", "", tuple(Column(c, c, latex_escape(c)) for c in columns))
    rows = []
    for model, scenes in results.items():
        vals = []
        for c in columns:
            v = scenes.get(c)
            if isinstance(v, Mapping):
                if "mAP" not in v:
                    raise ValueError(f"results[{model!r}][{c!r}] has no 'mAP' key")
                v = v["mAP"]
            vals.append(None if v is None else float(v))
        rows.append(Row(model, model, "model", vals, []))
    for k in range(len(columns)):  # best per column
        mask = _best_mask([r.values[k] for r in rows])
        for r, b in zip(rows, mask):
            r.bold.append(b)
    return Table("Model", "", [block], rows, row_latex=model_labels)


# --------------------------------------------------------------------------- renderers


def _fmt(v: float | None, digits: int) -> str:
    return MISSING if v is None else f"{v:.{digits}f}"


def to_markdown(table: Table, digits: int = 2) -> str:
    """GitHub Markdown: headers ``Precision (SIFT)``; group rows in italics; best in bold."""
    def cell(text: str) -> str:
        return text.replace("|", r"\|")

    if table.has_block_labels:
        heads = [f"{b.label} ({c.label})" for b in table.blocks for c in b.columns]
    else:
        heads = [c.label for c in table.columns]
    lines = ["| " + " | ".join([cell(table.corner)] + [cell(h) for h in heads]) + " |",
             "| --- |" + " ---: |" * len(heads)]
    for row in table.rows:
        label = f"*{cell(row.label)}*" if row.kind == "group" else cell(row.label)
        vals = [f"**{_fmt(v, digits)}**" if b else _fmt(v, digits)
                for v, b in zip(row.values, row.bold)]
        lines.append("| " + " | ".join([label] + vals) + " |")
    return "\n".join(lines) + "\n"


def to_latex(table: Table, digits: int = 2, caption: str | None = None, label: str | None = None,
             wide: bool = True) -> str:
    """LaTeX with booktabs rules, in the paper's layout; best values in ``\\textbf``.

    Without ``caption`` and ``label`` the result is a bare ``tabular``; with either, it is
    wrapped in a ``table*`` (``wide``) or ``table`` float, scaled to the text width with
    ``\\resizebox`` as in the paper. Needs ``\\usepackage{booktabs}`` (and ``graphicx`` for the
    float).
    """
    spec = "l" + "".join(" " + "c" * len(b.columns) for b in table.blocks)
    row_latex = table.row_latex
    lines = [rf"\begin{{tabular}}{{{spec}}}", r"\toprule"]
    if table.has_block_labels:
        cells = [latex_escape(table.corner)]
        rules = []
        start = 2
        for b in table.blocks:
            n = len(b.columns)
            cells.append(rf"\multicolumn{{{n}}}{{c}}{{{latex_escape(b.label)}}}")
            rules.append(rf"\cmidrule(lr){{{start}-{start + n - 1}}}")
            start += n
        lines.append(" & ".join(cells) + r" \\")
        lines.append(" ".join(rules))
        lines.append(" & ".join([latex_escape(table.sub_corner)]
                                + [c.latex for c in table.columns]) + r" \\")
    else:
        lines.append(" & ".join([latex_escape(table.corner)] + [c.latex for c in table.columns])
                     + r" \\")
    lines.append(r"\midrule")
    for i, row in enumerate(table.rows):
        if row.kind == "group" and lines[-1] != r"\midrule":
            lines.append(r"\midrule")
        vals = [rf"\textbf{{{_fmt(v, digits)}}}" if b else _fmt(v, digits)
                for v, b in zip(row.values, row.bold)]
        head = row_latex.get(row.key, latex_escape(row.label))
        lines.append(" & ".join([head] + vals) + r" \\")
        if row.kind == "group" and i + 1 < len(table.rows):
            lines.append(r"\midrule")
    lines += [r"\bottomrule", r"\end{tabular}"]
    body = "\n".join(lines)
    if caption is None and label is None:
        return body + "\n"
    env = "table*" if wide else "table"
    width = r"\textwidth" if wide else r"\columnwidth"
    out = [rf"\begin{{{env}}}[t]", r"\centering", rf"\resizebox{{{width}}}{{!}}{{%", body, "}"]
    if caption is not None:
        out.append(rf"\caption{{{caption}}}")
    if label is not None:
        out.append(rf"\label{{{label}}}")
    out.append(rf"\end{{{env}}}")
    return "\n".join(out) + "\n"


def to_csv(table: Table) -> str:
    """CSV: columns ``row, kind`` then one per value column (``metric:method``, or the scene for
    table 3); values at full precision (``repr``), empty where undefined."""
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["row", "kind"] + [c.key for c in table.columns])
    for row in table.rows:
        w.writerow([row.label, row.kind] + ["" if v is None else repr(float(v)) for v in row.values])
    return buf.getvalue()


def read_csv(text: str) -> dict[str, dict[str, float | None]]:
    """Parse :func:`to_csv` output: ``{row label: {column key: value or None}}``."""
    reader = csv.reader(_io.StringIO(text))
    try:
        header = next(reader)
    except StopIteration:
        raise ValueError("empty CSV: expected a header row 'row,kind,...'") from None
    if header[:2] != ["row", "kind"]:
        raise ValueError(f"CSV header must start with 'row,kind', got {header[:2]}")
    out = {}
    for lineno, rec in enumerate(reader, start=2):
        if len(rec) != len(header):
            raise ValueError(f"CSV line {lineno}: {len(rec)} fields, header has {len(header)}")
        out[rec[0]] = {k: (None if v == "" else float(v)) for k, v in zip(header[2:], rec[2:])}
    return out


# --------------------------------------------------------------------------- figures


def _curve_points(curve: Mapping) -> tuple[np.ndarray, np.ndarray]:
    """Recall, precision of the thresholds where the curve has predictions and both values."""
    p, r = curve["precision"], curve["recall"]
    n = curve.get("num_pred", [1] * len(p))
    keep = [i for i in range(len(p)) if p[i] is not None and r[i] is not None and n[i] > 0]
    return np.array([r[i] for i in keep], float), np.array([p[i] for i in keep], float)


def _style_axes(ax, title: str | None) -> None:
    ax.set_xlim(0.0, 1.02)
    ax.set_ylim(0.0, 1.02)
    ax.set_xlabel("Recall")
    ax.set_ylabel("Precision")
    ax.grid(True, alpha=0.3)
    if title:
        ax.set_title(title)


def plot_pr_methods(ax, results: Mapping[str, Mapping], group: str = "global",
                    title: str | None = None) -> None:
    """Draw one precision/recall curve per method (its ``group`` row: ``global`` by default)
    on ``ax``, as the paper's figure (a)-(c). Thresholds with no prediction left are skipped."""
    methods = _check_results(results)
    for m in methods:
        groups = results[m]["pr_curve"]["groups"]
        if group not in groups:
            raise ValueError(f"results[{m!r}] has no PR curve for group {group!r}; "
                             f"available: {list(groups)}")
        x, y = _curve_points(groups[group])
        ax.plot(x, y, marker="o", markersize=3, label=m)
    ax.legend(loc="lower left", fontsize="small")
    _style_axes(ax, title)


def plot_pr_parts(ax, result: Mapping, title: str | None = None) -> None:
    """Draw one precision/recall curve per part (class with ground truth) of one model on
    ``ax``, as the paper's figure (d)-(f)."""
    import matplotlib

    curves = result["pr_curve"]["per_class"]
    cmap = matplotlib.colormaps["tab20"]
    markers = "os^vD<>ph*"
    for c, (row, curve) in enumerate(zip(result["per_class"], curves)):
        if row["num_gt"] == 0:
            continue
        x, y = _curve_points(curve)
        # dark shades of tab20 first (0, 2, .., 18), then the light ones: neighbours differ
        shade = (2 * c) % 20 + (2 * c // 20) % 2
        ax.plot(x, y, marker=markers[c % len(markers)], markersize=3, color=cmap(shade),
                label=row["name"])
    ax.legend(loc="lower left", fontsize="x-small", ncol=2)
    _style_axes(ax, title)


def _figure(size=(5.0, 4.0)):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size)
    FigureCanvasAgg(fig)  # Agg canvas: no display and no pyplot state involved
    return fig


def pr_figure_methods(results: Mapping[str, Mapping], group: str = "global",
                      title: str | None = None):
    """A matplotlib ``Figure`` comparing the methods' precision/recall curves."""
    fig = _figure()
    plot_pr_methods(fig.add_subplot(1, 1, 1), results, group=group, title=title)
    fig.tight_layout()
    return fig


def pr_figure_parts(result: Mapping, title: str | None = None):
    """A matplotlib ``Figure`` with one precision/recall curve per part of one model."""
    fig = _figure()
    plot_pr_parts(fig.add_subplot(1, 1, 1), result, title=title)
    fig.tight_layout()
    return fig


def pr_figure_paper(results: Mapping[str, Mapping[str, Mapping]], model: str,
                    group: str = "global"):
    """The paper's whole precision/recall figure: one row per scene (``{scene: {model: result}}``,
    e.g. Simple, Hard, Overall), the models compared on the left, the parts of ``model`` on the
    right."""
    if not isinstance(results, Mapping) or not results:
        raise ValueError("results must be a non-empty dict {scene: {model: result}}")
    fig = _figure(size=(10.0, 4.0 * len(results)))
    for i, (scene, by_model) in enumerate(results.items()):
        if model not in by_model:
            raise ValueError(f"scene {scene!r} has no result for model {model!r}; "
                             f"it has {list(by_model)}")
        plot_pr_methods(fig.add_subplot(len(results), 2, 2 * i + 1), by_model, group=group,
                        title=f"({chr(97 + i)}) {scene}")
        plot_pr_parts(fig.add_subplot(len(results), 2, 2 * i + 2), by_model[model],
                      title=f"({chr(97 + len(results) + i)}) {scene}: {model}")
    fig.tight_layout()
    return fig


def figure_png(fig, dpi: int = 150) -> bytes:
    """PNG bytes of a figure (Agg)."""
    buf = _io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


# --------------------------------------------------------------------------- writers


def to_json(results) -> str:
    """Strict JSON text of results (numpy values converted; NaN/inf refused)."""
    try:
        return json.dumps(results, indent=2, allow_nan=False, default=json_default) + "\n"
    except ValueError as err:
        raise ValueError(f"results hold NaN or inf, which JSON cannot carry: {err}; "
                         "use None for undefined values") from None


def write_json(path: str | os.PathLike, results) -> Path:
    """Write results (any JSON-like structure, e.g. ``{method: result}``) atomically."""
    atomic_write_text(path, to_json(results))
    return Path(path)


def write_text(path: str | os.PathLike, text: str) -> Path:
    atomic_write_text(path, text)
    return Path(path)


def write_figure(path: str | os.PathLike, fig, dpi: int = 150) -> Path:
    """Render ``fig`` to PNG and write it atomically."""
    atomic_write_bytes(path, figure_png(fig, dpi=dpi))
    return Path(path)


def write_report(out_dir: str | os.PathLike, results: Mapping[str, Mapping], name: str = "results",
                 metrics: Sequence[str] = DEFAULT_METRICS,
                 method_labels: Mapping[str, str] | None = None, caption: str | None = None,
                 digits: int = 2) -> dict[str, Path]:
    """Write the whole report of ``{method: result}`` into ``out_dir``:

    ``<name>.md``, ``<name>.tex``, ``<name>.csv`` (the metrics table), ``<name>.json`` (the
    results), ``<name>_pr.png`` (methods compared) and ``<name>_pr_<method>.png`` (per part).
    :returns: ``{kind: path}``.
    """
    out = Path(out_dir)
    table = metrics_table(results, metrics=metrics, method_labels=method_labels)
    paths = {
        "markdown": write_text(out / f"{name}.md", to_markdown(table, digits)),
        "latex": write_text(out / f"{name}.tex", to_latex(table, digits, caption=caption,
                                                          label=f"tab:{name}" if caption else None)),
        "csv": write_text(out / f"{name}.csv", to_csv(table)),
        "json": write_json(out / f"{name}.json", results),
        "pr": write_figure(out / f"{name}_pr.png", pr_figure_methods(results, title=caption)),
    }
    for m, r in results.items():
        safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in m)
        paths[f"pr_{m}"] = write_figure(out / f"{name}_pr_{safe}.png", pr_figure_parts(r, title=m))
    return paths
