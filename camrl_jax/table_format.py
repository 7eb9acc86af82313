"""The results-table model: `Table` holds one metric's `mean [R, C]` and `se [R, C]` (rows =
tasks, columns = algorithms or presets) and writes it as Markdown, CSV or booktabs LaTeX with
the best of each row in bold (NaN marks a missing value, shown as n/a); `text_table_markdown`
and `text_table_latex` write a table of ready-made cells, which `comparison_cells` makes of a
`camrl_jax.aggregate.Comparison` (the rliable aggregates with their confidence intervals).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from camrl_jax.aggregate import Comparison, Estimate

_LATEX_SPECIAL = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
    # the default (OT1) font encoding prints these as other glyphs ("¿", "¡", "—") or, for the
    # Unicode minus, not at all
    ">": r"\textgreater{}",
    "<": r"\textless{}",
    "|": r"\textbar{}",
    "−": "$-$",
}


def latex_escape(text: str) -> str:
    """`text` with LaTeX's special characters (`\\ & % $ # _ { } ~ ^`) escaped, and `> < |`
    and the Unicode minus written so that the default font encoding prints them."""
    return "".join(_LATEX_SPECIAL.get(ch, ch) for ch in str(text))


@dataclass(frozen=True, eq=False)
class Table:
    """One metric as a table: `mean [R, C]` and `se [R, C]` of `rows` x `columns`.

    A NaN mean is shown as "n/a", a NaN se is not shown (e.g. an IQM row). The last
    `summary_rows` rows (mean over tasks, IQM) are set off by a rule in LaTeX. `name` is the
    metric ("return", "success"): the first CSV column and the LaTeX label `tab:<name>`.
    """

    rows: tuple[str, ...]
    columns: tuple[str, ...]
    mean: np.ndarray
    se: np.ndarray
    higher_is_better: bool = True
    digits: int = 2
    name: str = "value"
    caption: str = ""
    summary_rows: int = 0

    def __post_init__(self):
        rows, columns = tuple(map(str, self.rows)), tuple(map(str, self.columns))
        shape = (len(rows), len(columns))
        for field in ("mean", "se"):
            value = np.asarray(getattr(self, field), dtype=float)
            if value.shape != shape:
                raise ValueError(
                    f"Table {field} has shape {value.shape}; expected [R, C] = {list(shape)} "
                    f"for {len(rows)} rows and {len(columns)} columns"
                )
            object.__setattr__(self, field, value)
        if not 0 <= self.summary_rows <= len(rows):
            raise ValueError(f"invalid summary_rows={self.summary_rows}; it must lie in [0, R]")
        object.__setattr__(self, "rows", rows)
        object.__setattr__(self, "columns", columns)

    def _shown(self, value: float) -> str:
        return "n/a" if not math.isfinite(value) else f"{value:.{self.digits}f}"

    def best_per_row(self) -> np.ndarray:
        """`[R, C]` bool: the best mean of each row as shown (rounded to `digits`).

        Ties at the shown precision are all marked, except a row where every column shows the
        same value (nothing is best there); NaN and inf are never marked; a table with fewer
        than two columns marks nothing (there is nothing to compare).
        """
        rounded = [float(self._shown(m)) if math.isfinite(m) else np.nan for m in self.mean.flat]
        score = np.reshape(rounded, self.mean.shape) * (1 if self.higher_is_better else -1)
        valid = np.isfinite(score)
        if len(self.columns) < 2:
            return np.zeros(score.shape, bool)
        top = np.where(valid, score, -np.inf).max(axis=1, keepdims=True, initial=-np.inf)
        best = valid & (score == top)
        return best & ~best.all(axis=1, keepdims=True)

    def _cells(self, render) -> list[list[str]]:
        """`render(mean_text, se_text or "", is_best)` for every cell, `[R][C]`."""
        best = self.best_per_row()
        return [
            [
                render(self._shown(m), "" if np.isnan(s) else self._shown(s), b)
                for m, s, b in zip(self.mean[r], self.se[r], best[r])
            ]
            for r in range(len(self.rows))
        ]

    def to_markdown(self) -> str:
        """The caption (if any), then a Markdown table; best cells as `**mean (se)**`."""

        def cell(m, s, best):
            text = f"{m} ({s})" if s else m
            return f"**{text}**" if best else text

        rows = [[name, *line] for name, line in zip(self.rows, self._cells(cell))]
        return text_table_markdown(["task", *self.columns], rows, self.caption)

    def to_latex(self, label: str | None = None) -> str:
        """A booktabs `table*` in the paper's style: `mean (se)` cells, the best mean in
        `\\textbf{}`, names and caption escaped; `label` defaults to `tab:<name>`."""

        def cell(m, s, best):
            m = rf"\textbf{{{m}}}" if best else m
            return f"{m} ({s})" if s else m

        rows = [[latex_escape(name), *line] for name, line in zip(self.rows, self._cells(cell))]
        header = ["", *map(latex_escape, self.columns)]
        summary = self.summary_rows if 0 < self.summary_rows < len(rows) else 0
        return text_table_latex(
            header, rows, latex_escape(self.caption), label or f"tab:{self.name}", summary, False
        )

    def to_csv(self) -> str:
        """CSV text `metric,task,<c>,<c>_se,...`, one line per row; see `tables_to_csv`."""
        return tables_to_csv([self])


def csv_number(value) -> str:
    """A number as a CSV cell: exact (the shortest repr of the float), a NaN as an empty cell,
    so that `pandas.read_csv` reads a float column (never numpy's `np.float64(...)` repr)."""
    value = float(value)
    return "" if math.isnan(value) else repr(value)


def tables_to_csv(tables: Sequence[Table]) -> str:
    """Tables with the same columns as one CSV: header `metric,task,<c>,<c>_se,...`, then one
    line per row, `metric` = the table's `name`. Numbers are written exactly (shortest repr),
    a NaN as an empty cell, so `tables_from_csv` gives the numbers back."""
    columns = tables[0].columns
    for t in tables:
        if t.columns != columns:
            raise ValueError(f"tables with columns {list(t.columns)} and {list(columns)} differ")
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["metric", "task", *(x for c in columns for x in (c, f"{c}_se"))])
    for t in tables:
        for r, row in enumerate(t.rows):
            pairs = zip(t.mean[r], t.se[r])
            writer.writerow([t.name, row, *(csv_number(x) for p in pairs for x in p)])
    return out.getvalue()


def tables_from_csv(text: str) -> list[Table]:
    """Read `tables_to_csv`'s text back: one `Table` per metric, in order (names, rows, columns,
    mean and se; the formatting fields take their defaults)."""
    lines = list(csv.reader(io.StringIO(text)))
    header = lines[0] if lines else []
    columns = header[2::2]
    if header[:2] != ["metric", "task"] or header[3::2] != [f"{c}_se" for c in columns]:
        raise ValueError(f"not a results CSV: header {header}; expected metric,task,<c>,<c>_se")
    groups: dict[str, list[list[str]]] = {}
    for line in lines[1:]:
        groups.setdefault(line[0], []).append(line)
    parse = lambda cells: [float(x) if x else np.nan for x in cells]
    return [
        Table(
            rows=[line[1] for line in group],
            columns=columns,
            mean=np.array([parse(line[2::2]) for line in group]).reshape(len(group), -1),
            se=np.array([parse(line[3::2]) for line in group]).reshape(len(group), -1),
            name=name,
        )
        for name, group in groups.items()
    ]


def text_table_markdown(header: Sequence[str], rows: Sequence[Sequence[str]], caption="") -> str:
    """A Markdown table of ready-made cells (first column left-aligned), the caption above."""
    esc = lambda t: str(t).replace("|", r"\|")
    lines = [caption, ""] if caption else []
    lines += [
        "| " + " | ".join(map(esc, header)) + " |",
        "|---" + "|---:" * (len(header) - 1) + "|",
    ]
    lines += ["| " + " | ".join(map(esc, row)) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def text_table_latex(
    header: Sequence[str],
    rows: Sequence[Sequence[str]],
    caption: str,
    label: str,
    summary_rows: int = 0,
    escape: bool = True,
) -> str:
    """The same as a booktabs `table*`, a rule above the last `summary_rows` rows; cells and
    caption are escaped unless `escape` is off (they are LaTeX already)."""
    esc = latex_escape if escape else str
    body = [" & ".join(map(esc, cells)) + r" \\" for cells in rows]
    if summary_rows:
        body.insert(len(body) - summary_rows, r"\midrule")
    return "\n".join(
        [
            r"\begin{table*}",
            r"\centering",
            r"\scriptsize",
            rf"\caption{{{esc(caption)}}}",
            rf"\label{{{label}}}",
            r"\begin{tabular}{l" + "c" * (len(header) - 1) + "}",
            r"\toprule",
            " & ".join(map(esc, header)) + r" \\",
            r"\midrule",
            *body,
            r"\bottomrule",
            r"\end{tabular}",
            r"\end{table*}",
            "",
        ]
    )


# --- the aggregates of a comparison (camrl_jax.aggregate.compare_columns) ---------------------
def _ci(e: Estimate | None, digits: int) -> str:
    return "–" if e is None else f"{e.point:.{digits}f} [{e.low:.{digits}f}, {e.high:.{digits}f}]"


def comparison_cells(c: Comparison, return_digits: int = 1) -> tuple[list[str], list[list[str]]]:
    """Header and `[column][cell]` texts of the aggregate table: `point [low, high]`, returns
    with `return_digits` decimals."""
    digits = 2 if c.score == "success" else return_digits
    names = list(next(iter(c.estimates.values())))
    metrics = sorted({m for p in c.paired.values() for m in p}, reverse=True)
    header = ["algorithm", *names]
    if c.baseline:
        header += [f"P(X > {c.baseline})", *(f"{m} − {c.baseline}" for m in metrics)]
    rows = []
    for column, est in c.estimates.items():
        row = [column, *(_ci(est[n], digits) for n in names)]
        if c.baseline:
            paired = c.paired.get(column, {})
            row.append(_ci(c.improvement.get(column), 2))
            row += [_ci(paired.get(m), 2 if m == "success" else return_digits) for m in metrics]
        rows.append(row)
    return header, rows


def comparison_caption(c: Comparison, runs: Sequence[int], tasks: int, note: str) -> str:
    """What the aggregate table of `c` shows (`runs`: the run counts of its columns, `tasks`:
    their task count), then `note` (the protocol)."""
    sizes = sorted(set(runs))
    what = "success rates" if c.score == "success" else "returns"
    text = (
        f"rliable aggregates of the runs x tasks matrix of final-evaluation {what} "
        f"({'-'.join(map(str, sizes))} run(s) x {tasks} tasks per column), each with its 95% "
        f"stratified-bootstrap confidence interval ({c.reps:,} replications)"
    )
    if c.score == "success":
        text += "; optimality gap: 1 - mean(min(score, 1)), lower is better"
    if c.baseline:
        text += (
            f". P(X > {c.baseline}): the probability of improvement over {c.baseline}; "
            f"'− {c.baseline}': the paired difference of the per-seed task means (seed s "
            "against seed s) with its 95% bootstrap CI over seeds"
        )
    return f"{text}. {note}".strip()


def comparison_csv(c: Comparison) -> str:
    """One line per column and statistic: `column,statistic,point,low,high` (exact numbers)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["column", "statistic", "point", "low", "high"])
    for column, est in c.estimates.items():
        entries = [(f"{name} ({c.score})", e) for name, e in est.items()]
        if column in c.improvement:
            entries.append((f"P(X > {c.baseline})", c.improvement[column]))
        entries += [(f"paired {m} - {c.baseline}", e) for m, e in c.paired.get(column, {}).items()]
        for name, e in entries:
            writer.writerow([column, name, *(csv_number(v) for v in e)])
    return out.getvalue()
