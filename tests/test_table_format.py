"""`camrl_jax.table_format`: the table model's best-of-row marking and its Markdown, LaTeX and CSV
writers, and the ready-made-cell tables."""

from __future__ import annotations

import math

import numpy as np
import pytest

from camrl_jax.table_format import (
    Table,
    csv_number,
    latex_escape,
    tables_from_csv,
    tables_to_csv,
    text_table_latex,
    text_table_markdown,
)

NAN = math.nan


def table(mean, se=None, **changes):
    mean = np.asarray(mean, float)
    rows = [f"t{i}" for i in range(mean.shape[0])]
    columns = [f"c{j}" for j in range(mean.shape[1])]
    se = np.zeros_like(mean) if se is None else se
    return Table(rows, columns, mean, se, **changes)


def test_best_per_row_marks_ties_and_skips_nan():
    t = table(
        [
            [1.0, 3.0, 2.0],  # a clear best
            [5.0, 5.0, 1.0],  # a tie: both marked
            [2.0, 2.0, 2.0],  # all equal: nothing is best
            [NAN, 2.0, 2.0],  # a tie of all the values there are: both marked
            [NAN, 2.0, 1.0],  # NaN is never best
            [NAN, NAN, NAN],  # nothing to mark
            [1.04, 1.0449, 0.9],  # equal as shown with 1 digit (1.0, 1.0)
            [math.inf, 1.0, 0.0],  # inf is not a value
        ],
        digits=1,
    )
    expected = [
        [False, True, False],
        [True, True, False],
        [False, False, False],
        [False, True, True],
        [False, True, False],
        [False, False, False],
        [True, True, False],
        [False, True, False],
    ]
    np.testing.assert_array_equal(t.best_per_row(), expected)


def test_best_per_row_lower_is_better_and_one_column():
    np.testing.assert_array_equal(
        table([[1.0, 3.0], [-2.0, -1.0]], higher_is_better=False).best_per_row(),
        [[True, False], [True, False]],
    )
    assert not table([[1.0], [2.0]]).best_per_row().any()


def test_table_checks_shapes():
    with pytest.raises(ValueError, match=r"se has shape \(2,\); expected \[R, C\] = \[2, 1\]"):
        Table(["a", "b"], ["x"], [[1.0], [2.0]], [1.0, 2.0])


def test_markdown_table():
    t = Table(
        ["a", "mean"],
        ["camrl", "sac"],
        [[12.0, 8.0], [NAN, 0.5]],
        [[2.0, 0.0], [NAN, NAN]],
        digits=1,
        caption="Return.",
    )
    assert t.to_markdown() == (
        "Return.\n\n"
        "| task | camrl | sac |\n"
        "|---|---:|---:|\n"
        "| a | **12.0 (2.0)** | 8.0 (0.0) |\n"
        "| mean | n/a | **0.5** |\n"
    )


def test_latex_escape():
    assert latex_escape("a_b 50% x&y $1 #2 {c} ~^\\") == (
        r"a\_b 50\% x\&y \$1 \#2 \{c\} \textasciitilde{}\textasciicircum{}\textbackslash{}"
    )
    # the default OT1 encoding prints a bare ">" as "¿", "<" as "¡" and "|" as an em dash
    assert latex_escape("P(X > sac) < 1 | x − y") == (
        r"P(X \textgreater{} sac) \textless{} 1 \textbar{} x $-$ y"
    )


def test_latex_table_structure_bold_and_escaping():
    t = Table(
        ["pick_place", "50% task", "mean", "IQM"],
        ["camrl", "lambda2_0"],
        [[1.5, 2.25], [3.0, 1.0], [2.0, 2.0], [0.5, 0.75]],
        [[0.1, 0.2], [0.3, NAN], [0.4, 0.5], [NAN, NAN]],
        name="success",
        caption="Success rate (5 seeds, 100%).",
        summary_rows=2,
    )
    lines = t.to_latex().splitlines()
    assert lines[:6] == [
        r"\begin{table*}",
        r"\centering",
        r"\scriptsize",
        r"\caption{Success rate (5 seeds, 100\%).}",
        r"\label{tab:success}",
        r"\begin{tabular}{lcc}",
    ]
    assert lines[6:] == [
        r"\toprule",
        r" & camrl & lambda2\_0 \\",
        r"\midrule",
        r"pick\_place & 1.50 (0.10) & \textbf{2.25} (0.20) \\",
        r"50\% task & \textbf{3.00} (0.30) & 1.00 \\",
        r"\midrule",
        r"mean & 2.00 (0.40) & 2.00 (0.50) \\",  # all equal: no bold
        r"IQM & 0.50 & \textbf{0.75} \\",
        r"\bottomrule",
        r"\end{tabular}",
        r"\end{table*}",
    ]
    assert t.to_latex(label="tab:x").count(r"\label{tab:x}") == 1


def test_csv_round_trip():
    ret = Table(
        ["reach-v3", "a,b", "mean"],
        ["camrl", "sac"],
        [[1.0 / 3.0, -2.5], [NAN, 1e9], [7.0, 0.1]],
        [[0.1, 0.0], [NAN, 3.0], [NAN, 0.2]],
        name="return",
    )
    suc = Table(
        ["reach-v3", "IQM"],
        ["camrl", "sac"],
        [[1.0, 0.5], [0.75, 0.5]],
        [[0.0, 0.5], [NAN, NAN]],
        name="success",
    )
    text = tables_to_csv([ret, suc])
    assert text.splitlines()[:3] == [
        "metric,task,camrl,camrl_se,sac,sac_se",
        "return,reach-v3,0.3333333333333333,0.1,-2.5,0.0",
        'return,"a,b",,,1000000000.0,3.0',
    ]
    back = tables_from_csv(text)
    assert [t.name for t in back] == ["return", "success"]
    for original, read in zip([ret, suc], back):
        assert read.rows == original.rows and read.columns == original.columns
        np.testing.assert_array_equal(read.mean, original.mean)  # exact, NaN == NaN
        np.testing.assert_array_equal(read.se, original.se)
    assert ret.to_csv() == tables_to_csv([ret])


def test_csv_errors():
    t1 = table([[1.0, 2.0]])
    t2 = Table(["a"], ["x", "y"], [[1.0, 2.0]], [[0.0, 0.0]])
    with pytest.raises(ValueError, match=r"columns \['x', 'y'\] and \['c0', 'c1'\] differ"):
        tables_to_csv([t1, t2])
    with pytest.raises(ValueError, match="not a results CSV"):
        tables_from_csv("task,camrl_return\na,1\n")


def test_text_tables_of_ready_made_cells():
    header, rows = ["algorithm", "IQM", "x − sac"], [["a|b", "0.50 [0.1, 0.9]", "0.1 [0, 0.2]"]]
    md = text_table_markdown(header, rows, "Caption & more").splitlines()
    assert md[:2] == ["Caption & more", ""]
    assert md[2] == "| algorithm | IQM | x − sac |" and md[3] == "|---|---:|---:|"
    assert md[4] == r"| a\|b | 0.50 [0.1, 0.9] | 0.1 [0, 0.2] |"
    tex = text_table_latex(header, rows, "50% & more", "tab:x", summary_rows=1)
    assert r"\caption{50\% \& more}" in tex and r"\label{tab:x}" in tex
    assert r"algorithm & IQM & x $-$ sac \\" in tex
    # the rule before the last (summary) row
    assert tex.index(r"\midrule", tex.index(r"\midrule") + 1) < tex.index(r"a\textbar{}b")
    header = ["algorithm", "P(X > sac)"]
    tex = text_table_latex(header, [["a", "0.5"]], "P(X > sac): improvement", "tab:y")
    assert r"algorithm & P(X \textgreater{} sac) \\" in tex and ">" not in tex


def test_csv_numbers_are_plain_floats():
    # numpy 2's repr of its scalars is "np.float64(0.04)": a CSV of those reads as strings
    assert [csv_number(x) for x in (np.float64(0.04), np.float32(0.5), 3, NAN)] == [
        "0.04",
        "0.5",
        "3.0",
        "",
    ]
