"""The paper's CAMRL figures, drawn from a CAMRL run's records (or, for Figure 2, computed):
`transfer_rank` (B - I beside the mutual-evaluation rank matrix PR, Figure 4), `i_mul_curves`
(I_mul and its three terms), `frank_wolfe_convergence` (objective and gap per Frank-Wolfe
iteration, the appendix figure; `frank_wolfe_progress` counts, over every position, how often
it ends above its warm start), `soft_rank_curves` (the tanh rank function for several d,
Figure 2) and `diagnostic_curves` (what Omega does to the actors: their squared norms, dead
units and Omega's gradient ratio per task, for CAMRL and SAC runs alike). Each takes a run or
seeds of one run: `i_mul_curves` and `diagnostic_curves` draw the mean over the seeds,
`transfer_rank` and `frank_wolfe_convergence` the first seed's records, saying so in the
title. Epochs are drawn numbered from 1 (the record's `epoch` + 1); arguments and returned
`epochs` are the records' 0-based ones. Every figure function writes one PNG and returns the
arrays it plotted.
"""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator
from plots import STYLE, Run, as_array, as_runs, first_seed, integer_x, save, task_ticks, title

from camrl_jax import soft_rank
from camrl_jax.camrl.ranking import hard_rank

TERM_LABELS = ("(i) exp(-n/a)", "(ii) exp(-b L_nor)", "(iii) fraction of outlying returns")


# --- 2. B - I beside the performance-rank matrix PR ----------------------------------------
def performance_rank(performance: np.ndarray) -> np.ndarray:
    """The paper's PR (Sec. 5, "Analysis on the transfer matrix B"): each column `t` of
    `p [T, T]` (row = policy s, column = task t) ranked from minimum to maximum over its
    measured entries (1 = worst, ties share the average rank); NaN where `p` is not measured.
    """
    p = np.asarray(performance, float)
    pr = np.full(p.shape, np.nan)
    for t in range(p.shape[1]):
        col = p[:, t]
        ok = np.isfinite(col)
        v = col[ok]
        below = np.sum(v[None, :] < v[:, None], axis=1)
        tied = np.sum(v[None, :] == v[:, None], axis=1) - 1
        pr[ok, t] = 1.0 + below + 0.5 * tied
    return pr


def _camrl_record(run: Run, epoch: int | None) -> dict:
    recs = [r for r in run.records if "transfer" in r]
    if epoch is None:
        return recs[-1]
    for r in recs:
        if r["epoch"] == epoch:
            return r
    raise ValueError(
        f"epoch {epoch} is not in {run.path}: epochs {recs[0]['epoch']}..{recs[-1]['epoch']}"
    )


def _annotate(ax, image, matrix, text, size: int) -> None:
    """Write `text(value)` in each finite cell, white on the dark half of the colour map."""
    for (s, t), v in np.ndenumerate(matrix):
        if np.isfinite(v):
            color = "white" if image.norm(v) < 0.5 else "black"
            ax.text(t, s, text(v), ha="center", va="center", fontsize=size, color=color)


def transfer_rank(runs, out: Path, epoch: int | None = None, name=None) -> dict:
    """`B - I` beside `PR` of the first of `runs` at `epoch` (default: the last), rows = source
    task s (row of B, policy of p), columns = target task t; unmeasured PR entries grey.
    Returns `epoch`, `b_minus_i [T, T]`, `performance [T, T]` (NaN = not measured), `pr`."""
    runs = as_runs(runs)
    run = runs[0]
    rec = _camrl_record(run, epoch)
    b_minus_i = as_array(rec["transfer"])
    num = b_minus_i.shape[0]
    b_minus_i -= np.eye(num)
    perf = as_array(rec["performance"]) if "performance" in rec else np.full((num, num), np.nan)
    pr = performance_rank(perf)
    side = float(np.clip(0.42 * num + 3.0, 6.0, 15.0))
    with plt.rc_context(STYLE):
        fig, (ax_b, ax_p) = plt.subplots(1, 2, figsize=(2 * side + 1.5, side), layout="constrained")
        cmap = matplotlib.colormaps["viridis"].with_extremes(bad="lightgrey")
        im_b = ax_b.imshow(b_minus_i, cmap=cmap)
        im_p = ax_p.imshow(np.ma.masked_invalid(pr), cmap=cmap, vmin=1, vmax=max(num - 1, 1.5))
        fig.colorbar(im_b, ax=ax_b, shrink=0.8, label="B_st - I_st (transfer from s to t)")
        bar = fig.colorbar(im_p, ax=ax_p, shrink=0.8, label="rank of p_st in column t (1 = worst)")
        bar.locator = MaxNLocator(integer=True)
        bar.update_ticks()
        peak = np.max(np.abs(b_minus_i))
        unit = 10.0 ** np.floor(np.log10(peak)) if peak > 0 else 1.0  # cell labels: 1 to 10
        cells = (
            (ax_b, im_b, b_minus_i, lambda v: f"{v / unit:.2f}"),
            (ax_p, im_p, pr, "{:g}".format),
        )
        for ax, image, matrix, text in cells:
            task_ticks(ax, run.task_names, num)
            ax.set_xlabel("target task t")
            ax.set_ylabel("source task s")
            if num <= 12:
                _annotate(ax, image, matrix, text, 10 if num <= 8 else 8)
        ax_b.set_title(
            "B - I (transfer matrix" + (f"; cells in units of {unit:g})" if num <= 12 else ")")
        )
        ax_p.set_title("PR: performance rank of mutual evaluation")
        fig.legend(
            handles=[Patch(color="lightgrey", label="PR: not measured")], loc="outside lower center"
        )
        shown = f"epoch {rec['epoch'] + 1}, {first_seed(runs)}"
        title(
            fig, f"{name or run.algo}: transfer matrix and mutual-evaluation ranks, {shown}", runs
        )
        save(fig, out)
    return {"epoch": rec["epoch"], "b_minus_i": b_minus_i, "performance": perf, "pr": pr}


# --- 3. I_mul and its terms ------------------------------------------------------------------
def _spans(epochs: np.ndarray, flags: np.ndarray) -> list[tuple[float, float]]:
    """`(start - 0.5, width)` of each run of consecutive epochs with `flags` set."""
    spans, start = [], None
    for k, (e, on) in enumerate(zip(epochs, flags)):
        if on and start is None:
            start = e
        if start is not None and (not on or k == len(epochs) - 1 or epochs[k + 1] != e + 1):
            end = e if on else epochs[k - 1]
            spans.append((start - 0.5, end - start + 1.0))
            start = None
    return spans


def i_mul_curves(runs, out: Path, name=None) -> dict:
    """`I_mul` and its three terms (SPEC section 3) over the epochs every seed of `runs`
    records, mean over the seeds (with several, each seed's curves faint), curriculum epochs
    shaded (darker where more seeds are in curriculum mode) and the end of the warm-up marked.
    Returns `epochs [E]`, `i_mul [E]` and `terms [E, 3]` (means over seeds), `curriculum [E]`
    (the fraction of seeds in curriculum mode), `seeds_i_mul [S, E]`, `seeds_terms [S, E, 3]`."""
    runs = as_runs(runs)
    by_epoch = [{r["epoch"]: r for r in run.records if "i_mul" in r} for run in runs]
    epochs = np.array(sorted(set.intersection(*(set(b) for b in by_epoch))), int)
    recs = [[b[e] for e in epochs] for b in by_epoch]  # [S][E]
    i_mul = as_array([[r["i_mul"] for r in rs] for rs in recs]).reshape(len(runs), len(epochs))
    terms = as_array([[r["i_mul_terms"] for r in rs] for rs in recs])
    terms = terms.reshape(len(runs), len(epochs), 3)
    modes = np.array([[r.get("mode") == "curriculum" for r in rs] for rs in recs], bool)
    warmup = runs[0].config.get("config", {}).get("camrl", {}).get("warmup_epochs")
    several, xs = len(runs) > 1, epochs + 1
    with plt.rc_context(STYLE):
        fig, ax = plt.subplots(figsize=(11, 5.5), layout="constrained")
        shading = {"transform": ax.get_xaxis_transform(), "color": "tab:green"}
        for flags in modes:
            ax.broken_barh(_spans(xs, flags), (0, 1), alpha=0.12 if several else 0.18, **shading)
        if warmup:
            label = f"end of warm-up ({warmup} epochs)"
            ax.axvline(warmup + 0.5, color="grey", linestyle=":", linewidth=1.5, label=label)
        curves = [(terms[..., k], f"C{k}", 1.5, f"term {TERM_LABELS[k]}") for k in range(3)]
        curves.append((i_mul, "black", 2.2, "I_mul = mean of the terms"))
        for values, color, width, label in curves:
            for seed in values if several else ():
                ax.plot(xs, seed, color=color, linewidth=0.8, alpha=0.3)
            ax.plot(xs, values.mean(axis=0), color=color, linewidth=width, label=label)
        ax.set_xlabel("epoch")
        ax.set_ylabel("value")
        integer_x(ax)
        ax.grid(alpha=0.3)
        shade = "curriculum epoch" + (" (darker: more seeds)" if several else "")
        handles = [Patch(color="tab:green", alpha=0.18, label=shade)]
        fig.legend(
            handles=handles + ax.get_legend_handles_labels()[0], loc="outside lower center", ncol=3
        )
        shown = f"mean of {len(runs)} seeds, thin: each seed" if several else first_seed(runs)
        count = f"{int(modes.sum())} of {modes.size} {'seed-' if several else ''}epochs"
        text = f"{name or runs[0].algo}: I_mul and its terms, {shown} ({count} in curriculum mode)"
        title(fig, text, runs)
        save(fig, out)
    return {
        "epochs": epochs,
        "i_mul": i_mul.mean(axis=0),
        "terms": terms.mean(axis=0),
        "curriculum": modes.mean(axis=0),
        "seeds_i_mul": i_mul,
        "seeds_terms": terms,
    }


# --- 4. Frank-Wolfe convergence --------------------------------------------------------------
def _fw_panel(ax, values: np.ndarray, gaps: np.ndarray, heading: str) -> list:
    """One position: J per iteration (left axis), the gap on a log right axis; the lines."""
    iters = np.arange(len(values))
    (value_line,) = ax.plot(iters, values, marker="o", color="C0", label="objective J(b_k)")
    ax.set(title=heading, xticks=iters, xlabel="Frank-Wolfe iteration k")
    ax.set_ylabel("J", color="C0")
    ax.grid(alpha=0.3)
    gap_ax = ax.twinx()
    label = "gap <g_k, b_k - s_k> (right axis, log; 0 not drawn)"
    positive = np.where(gaps > 0, gaps, np.nan)
    (gap_line,) = gap_ax.plot(iters, positive, "s--", color="C3", label=label)
    if np.any(gaps > 0):
        gap_ax.set_yscale("log")
    gap_ax.set_ylabel("gap", color="C3")
    return [value_line, gap_line]


def frank_wolfe_convergence(runs, out: Path, max_positions: int = 8, name=None) -> dict:
    """Objective `J(b_k)` and gap `<g_k, b_k - s_k>` (log scale) per Frank-Wolfe iteration,
    one panel per curriculum position of the first of `runs`, up to `max_positions` spread
    evenly over the run. Returns `epochs [P]`, `positions [P]` (0-based), `tasks [P]`,
    `values [P, M]`, `gaps [P, M]`."""
    runs = as_runs(runs)
    run = runs[0]
    found = [(r["epoch"], i, p) for r in run.records for i, p in enumerate(r.get("positions", []))]
    if not found:
        raise ValueError(f"{run.path} has no curriculum epoch")
    pick = np.unique(np.linspace(0, len(found) - 1, min(max_positions, len(found))).round())
    chosen = [found[int(k)] for k in pick]
    result = {
        "epochs": np.array([e for e, _, _ in chosen]),
        "positions": np.array([i for _, i, _ in chosen]),
        "tasks": np.array([p["task"] for _, _, p in chosen]),
        "values": as_array([p["values"] for _, _, p in chosen]),
        "gaps": as_array([p["gaps"] for _, _, p in chosen]),
    }
    cols = min(len(chosen), 4)
    rows = math.ceil(len(chosen) / cols)
    with plt.rc_context(STYLE):
        size = (4.6 * cols, 3.6 * rows + 1.0)
        fig, axes = plt.subplots(rows, cols, figsize=size, squeeze=False, layout="constrained")
        for ax in axes.flat[len(chosen) :]:
            ax.set_visible(False)
        for k, (e, i, p) in enumerate(chosen):
            panel = f"epoch {e + 1}, position {i + 1}: {run.task_names[p['task']]}"
            lines = _fw_panel(axes.flat[k], result["values"][k], result["gaps"][k], panel)
        fig.legend(handles=lines, loc="outside lower center", ncol=2)
        shown = f"{len(chosen)} of {len(found)} curriculum positions, {first_seed(runs)}"
        title(fig, f"{name or run.algo}: Frank-Wolfe convergence, {shown}", runs)
        save(fig, out)
    return result


def frank_wolfe_progress(runs) -> dict:
    """Frank-Wolfe's progress at every curriculum position of every seed of `runs` (issue 28):
    `J(b_0)` (the warm start, `values[0]`), `J(b_M)` (the row it returns, `final_value`) and
    the best iterate's. Keys: `positions`; `ends_above_start` (`J(b_M) > J(b_0)`) and its
    `_fraction`; `best_is_start` (no iterate below the warm start); `first_step_up` (`J(b_1) >
    J(b_0)`: the first step, `gamma_0 = 1`, jumps to a vertex whatever `b_0` was) and
    `first_step_up_of_ends_above`; the medians over positions of `J(b_M) - J(b_0)` and of
    `J(b_best) - J(b_0)`; `without_final_value`, positions recorded before `final_value`
    existed (skipped). Plain numbers (JSON)."""
    start, end, best, first, skipped = [], [], [], [], 0
    for run in as_runs(runs):
        for record in run.records:
            for p in record.get("positions") or []:
                if p.get("final_value") is None:
                    skipped += 1
                    continue
                values = np.asarray(p["values"], float)
                start.append(values[0])
                end.append(float(p["final_value"]))
                best.append(min(values.min(), end[-1]))
                first.append(len(values) > 1 and values[1] > values[0])
    start, end, best = (np.asarray(x, float) for x in (start, end, best))
    first = np.asarray(first, bool)
    above = end > start
    median = lambda x: float(np.median(x)) if len(x) else None
    return {
        "positions": len(start),
        "ends_above_start": int(above.sum()),
        "ends_above_start_fraction": float(above.mean()) if len(start) else None,
        "best_is_start": int((best >= start).sum()),
        "first_step_up": int(first.sum()),
        "first_step_up_of_ends_above": int((first & above).sum()),
        "median_end_minus_start": median(end - start),
        "median_best_minus_start": median(best - start),
        "without_final_value": skipped,
    }


# --- 5. the soft rank for several d ---------------------------------------------------------
def soft_rank_curves(
    out: Path,
    ds=(1.0, 10.0, 100.0, 200.0),
    others=(0.005, 0.015, 0.03, 0.04),
    sweep=(-0.01, 0.06),
    num: int = 401,
) -> dict:
    """Figure 2: `camrl_jax.soft_rank` of entry 0 of `[x, *others]` as `x` sweeps `sweep`, for
    each `d`, beside the exact rank (`hard_rank`). The default `others` lie in the l1-ball of
    radius 0.05 where the rows of B live. Returns `x [num]`, `ds [D]`, `soft [D, num]`,
    `hard [num]`, `others [n]`."""
    x = np.linspace(*sweep, num)
    vectors = jnp.asarray(
        np.column_stack([x, np.broadcast_to(others, (num, len(others)))]), jnp.float32
    )
    soft = np.stack(
        [np.asarray(jax.vmap(lambda v, d=d: soft_rank(v, d))(vectors)[:, 0]) for d in ds]
    )
    hard = np.asarray(jax.vmap(hard_rank)(vectors)[:, 0])
    with plt.rc_context(STYLE):
        fig, ax = plt.subplots(figsize=(9, 6), layout="constrained")
        for k, d in enumerate(ds):
            ax.plot(x, soft[k], color=f"C{k}", linewidth=2, label=f"soft rank, d = {d:g}")
        ax.plot(x, hard, color="black", linewidth=1.2, label="exact rank (d → ∞)")
        ax.vlines(
            others,
            0,
            1,
            transform=ax.get_xaxis_transform(),
            color="grey",
            linestyles="--",
            linewidth=1,
            label="values of the other entries",
        )
        ax.set_xlabel("value x of the swept entry")
        ax.set_ylabel("rank of the swept entry (1 = largest)")
        ax.set_yticks(range(1, len(others) + 2))
        ax.grid(alpha=0.3)
        fig.legend(loc="outside lower center", ncol=3)
        fig.suptitle(f"Soft rank y = 1 + Σ σ_d(x_s - x) of one entry among {len(others) + 1}")
        save(fig, out)
    return {"x": x, "ds": np.asarray(ds), "soft": soft, "hard": hard, "others": np.asarray(others)}


# --- network diagnostics over epochs (issue: CAMRL that does no harm) ------------------------
DIAGNOSTIC_LABELS = {
    "actor_sq_norm": "actor ||w||^2",
    "actor_dead_units": "dead first-layer units (fraction)",
    "omega_grad_ratio": "||grad kappa Omega|| / ||grad L|| (curriculum)",
    "omega_pull_ratio": "its parameter-space part / ||grad L||",
}


def diagnostic_curves(runs, out: Path, name=None) -> dict | None:
    """`diagnostics.png`: one panel per recorded diagnostic (`DIAGNOSTIC_LABELS`), one line per
    task, the mean over the seeds `runs` at each epoch that records it (the gradient ratio only
    in curriculum epochs, log scale). Returns `{key: (epochs [E], mean [E, T])}`, or None (and
    draws nothing) if no run records any diagnostic."""
    runs = as_runs(runs)
    names, curves = runs[0].task_names, {}
    for key in DIAGNOSTIC_LABELS:
        by_epoch = [{r["epoch"]: as_array(r[key]) for r in run.records if key in r} for run in runs]
        epochs = sorted(set().union(*by_epoch))
        if epochs:
            values = np.full((len(runs), len(epochs), len(names)), np.nan)
            for s, recs in enumerate(by_epoch):
                for e, epoch in enumerate(epochs):
                    if epoch in recs:
                        values[s, e] = recs[epoch]
            curves[key] = (np.asarray(epochs), np.nanmean(values, axis=0))
    if not curves:
        return None
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(
            1, len(curves), figsize=(5 * len(curves), 4), squeeze=False, layout="constrained"
        )
        for ax, (key, (epochs, mean)) in zip(axes.flat, curves.items()):
            marker = "." if len(epochs) < 40 else None
            for t, task in enumerate(names):
                ax.plot(epochs + 1, mean[:, t], color=f"C{t % 10}", marker=marker, label=task)
            if key.startswith("omega_"):
                ax.set_yscale("log")
            ax.set_title(DIAGNOSTIC_LABELS[key])
            ax.set_xlabel("epoch")
            ax.grid(alpha=0.3)
            integer_x(ax)
        ncol = min(len(names), 5)
        fig.legend(*axes.flat[0].get_legend_handles_labels(), loc="outside lower center", ncol=ncol)
        shown = "mean over seeds" if len(runs) > 1 else first_seed(runs)
        title(fig, f"{name or runs[0].algo}: network diagnostics per task, {shown}", runs)
        save(fig, out)
    return curves
