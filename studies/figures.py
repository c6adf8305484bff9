"""Figures and tables from Monte Carlo results (``sortcal study figures RESULTS -o DIR``).

Every figure plots the held-out *physical* command error |FK_true(IK_nominal(cmd)) − truth| in
mm, pooled over the cells (seeds) of a condition: "mean" is the mean over all held-out targets
of all cells, "p95" the median over cells of each cell's 95th percentile.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from studies.montecarlo.conditions import ALL_METHODS, CONDITIONS, N_BINS, X_BIN_EDGES_MM
from studies.montecarlo.store import read_results
from studies.montecarlo.tables import condition_table, format_headline, headline_table

STYLE = {
    "paper": dict(color="tab:orange", marker="s"),
    "paper-lsq": dict(color="tab:green", marker="^"),
    "traditional": dict(color="tab:red", marker="v"),
    "joint-rigid": dict(color="tab:purple", marker="D"),
    "joint": dict(color="tab:blue", marker="o"),
}
ERROR_LABEL = "held-out command error (mm)"
DPI = 120


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _methods(df):
    present = set(df["method"])
    return [m for m in ALL_METHODS if m in present]


def pooled(df, condition: str, method: str) -> dict | None:
    d = df[(df["condition"] == condition) & (df["method"] == method)]
    ok = d[d["ok"]]
    if ok.empty:
        return None
    w = ok["n_heldout"].astype(float)
    return {"mean": float(np.average(ok["mean_mm"], weights=w)),
            "p95": float(ok["p95_mm"].median()),
            "rms": float(np.sqrt(np.average(ok["rms_mm"] ** 2, weights=w))),
            "cells": int(len(d)), "failed": int((~d["ok"]).sum())}


def _sweep(ax, df, series, xlabel, title, methods, log=True, ticklabels=None):
    """series: [(x value, condition name)], plotted in x order for every method."""
    present = set(df["condition"])
    series = sorted([(x, c) for x, c in series if c in present])
    if not series:
        ax.text(0.5, 0.5, "no data for these conditions", ha="center", va="center",
                transform=ax.transAxes)
        ax.set_title(title)
        return False
    failures = []
    for m in methods:
        xs, mean, p95 = [], [], []
        for x, c in series:
            s = pooled(df, c, m)
            xs.append(x)
            mean.append(s["mean"] if s else math.nan)
            p95.append(s["p95"] if s else math.nan)
        st = STYLE.get(m, {})
        ax.plot(xs, mean, label=f"{m} mean", linestyle="-", **st)
        ax.plot(xs, p95, linestyle="--", alpha=0.6, color=st.get("color"),
                marker=st.get("marker"), markerfacecolor="none")
        for _, c in series:   # a method that failed on a condition is listed, not hidden
            d = df[(df["condition"] == c) & (df["method"] == m)]
            nf = int((~d["ok"]).sum())
            if nf:
                failures.append(f"{c}: {m} failed {nf}/{len(d)}")
    if failures:
        ax.text(0.02, 0.02, "\n".join(failures), transform=ax.transAxes, fontsize=6,
                va="bottom", ha="left", color="darkred",
                bbox=dict(facecolor="white", alpha=0.8, edgecolor="none"))
    if log:
        ax.set_yscale("log")
    if ticklabels:
        ax.set_xticks([x for x, _ in series], [ticklabels.get(x, str(x)) for x, _ in series])
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ERROR_LABEL)
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    return True


def _save(fig, out: Path, name: str, **layout) -> Path:
    """tight layout, PNG at :data:`DPI`, figure closed; the path written."""
    import matplotlib.pyplot as plt
    import os
    fig.tight_layout(**layout)
    path = out / name
    tmp = out / f".{name}.{os.getpid()}.tmp.png"      # a reader never sees half a PNG
    try:
        fig.savefig(tmp, dpi=DPI)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
        plt.close(fig)
    return path


def _legend_note(fig):
    fig.text(0.01, 0.005, "solid: mean over all held-out targets of all cells; dashed: median "
             "over cells of the cell's 95th percentile", fontsize=7)


def fig_position(df, out: Path, methods, condition="default") -> Path | None:
    """The paper's Table 1 view over the whole workspace: error vs position along the belt."""
    d = df[(df["condition"] == condition) & df["ok"]]
    if d.empty:
        return None
    plt = _plt()
    centres = 0.5 * (np.array(X_BIN_EDGES_MM[:-1]) + np.array(X_BIN_EDGES_MM[1:]))
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    travel = []
    for m in methods:
        dm = d[d["method"] == m]
        if dm.empty:
            continue
        mean, lo, hi = [], [], []
        for k in range(N_BINS):
            n = dm[f"bin_n_x{k}"].astype(float).fillna(0)
            e = dm[f"bin_mean_x{k}"].astype(float)
            good = n > 0
            if not good.any():
                mean.append(math.nan), lo.append(math.nan), hi.append(math.nan)
                continue
            mean.append(float(np.average(e[good], weights=n[good])))
            lo.append(float(np.percentile(e[good], 10)))
            hi.append(float(np.percentile(e[good], 90)))
        st = STYLE.get(m, {})
        ax.plot(centres, mean, label=m, **st)
        ax.fill_between(centres, lo, hi, color=st.get("color"), alpha=0.12)
        travel.append((dm["travel_min_mm"].min(), dm["travel_max_mm"].max()))
    ax.set_yscale("log")
    ax.set_xlabel("robot x of the target at the grasp (mm): position along the belt, "
                  "downstream →")
    ax.set_ylabel(f"mean {ERROR_LABEL}")
    tr = (min(t[0] for t in travel), max(t[1] for t in travel)) if travel else (0, 0)
    ax.set_title(f"Error along the belt ({condition} condition, {d['seed'].nunique()} cells); "
                 f"belt travel sighting→grasp {tr[0]:.0f}–{tr[1]:.0f} mm", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.text(0.01, 0.005, "line: mean over targets in the 200 mm bin, all cells; band: 10–90 % "
             "of the per-cell bin means", fontsize=7)
    return _save(fig, out, "error_vs_belt_position.png", rect=(0, 0.03, 1, 1))


def _two_panel(df, out, name, panels, methods, suptitle):
    plt = _plt()
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 4.6), squeeze=False)
    any_data = False
    for ax, panel in zip(axes[0], panels, strict=False):
        series, xlabel, title = panel[:3]
        ticks = panel[3] if len(panel) > 3 else None
        any_data |= _sweep(ax, df, series, xlabel, title, methods, ticklabels=ticks)
    if not any_data:
        plt.close(fig)
        return None
    axes[0][0].legend(fontsize=7)
    fig.suptitle(suptitle, fontsize=10)
    _legend_note(fig)
    return _save(fig, out, name, rect=(0, 0.03, 1, 0.96))


def _cfg_value(condition, field):
    from studies.cell import CellConfig
    overrides = CONDITIONS[condition][1]
    return overrides.get(field, getattr(CellConfig(), field))


def _figure(field, scale=None):
    """x of a condition: one of its CellConfig figures (times ``scale``)."""
    if scale is None:
        return lambda c: _cfg_value(c, field)
    return lambda c: scale * _cfg_value(c, field)


def _tilt_deg(c):
    return math.hypot(_cfg_value(c, "belt_pitch_deg"), _cfg_value(c, "belt_roll_deg"))


@dataclass(frozen=True)
class Panel:
    """One sweep: conditions along x (``x(condition)``), plotted for every method."""

    conditions: tuple
    x: Callable
    xlabel: str
    title: str
    ticklabels: dict | None = None

    def series(self):
        return [(self.x(c), c) for c in self.conditions]


# file name → (figure title, panels)
SWEEP_FIGURES = {
    "error_vs_touches.png": ("Error vs number of touches", (
        Panel(("touches30", "default", "touches75"), _figure("n_touches"),
              "touches in the session (targets ≈ touches / 2.2)", "Number of touches"),)),
    "error_vs_noise.png": (
        "Error vs measurement noise (the joint fit assumes σ = 0.25 mm, 0.3 px)", (
            Panel(("touch0.1", "default", "touch0.5"), _figure("touch_noise_mm"),
                  "pendant touch noise σ per axis (mm)", "Pendant (touch) noise"),
            Panel(("pixel0.1", "default", "pixel1.0"), _figure("pixel_noise_px"),
                  "camera pixel noise σ (px)", "Camera noise"))),
    "error_vs_misalignment.png": ("Error vs belt misalignment", (
        Panel(("yaw0", "default", "yaw3"), _figure("belt_yaw_deg"),
              "belt yaw against robot x (deg)", "Belt yaw"),
        Panel(("tilt0", "default", "tilt1"), _tilt_deg,
              "belt tilt √(pitch² + roll²) (deg)", "Belt tilt"))),
    "error_vs_robot_encoder_heights.png": (
        "Error vs Delta errors, encoder scale error and target heights", (
            Panel(("delta0", "default", "delta2"), _figure("delta_error_scale"),
                  "Delta manufacturing error (× the mm-level default)", "Delta errors"),
            Panel(("encoder0", "default", "encoder5"), _figure("encoder_scale_spread", 100),
                  "encoder scale: true within ± this of nominal (%)", "Encoder scale error"),
            Panel(("heights0", "default"), {"heights0": 0, "default": 1}.get,
                  "heights of the calibration targets (mm)", "Heights used",
                  {0: "all 0 (on the belt)", 1: "0–150 (gauge blocks)"}))),
}


def fig_sweeps(df, out, methods) -> list[Path | None]:
    """Every figure of :data:`SWEEP_FIGURES` (None where the results have none of its data)."""
    return [_two_panel(df, out, name, [(p.series(), p.xlabel, p.title, p.ticklabels)
                                       for p in panels], methods, title)
            for name, (title, panels) in SWEEP_FIGURES.items()]


def fig_coverage(df, out, methods):
    m_u = [m for m in methods if df[(df["method"] == m)]["coverage_u95"].notna().any()]
    conds = [c for c in CONDITIONS if c in set(df["condition"])]
    if not m_u or not conds:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(6, 0.55 * len(conds) + 2), 4.5))
    width = 0.8 / len(m_u)
    for j, m in enumerate(m_u):
        vals = []
        for c in conds:
            d = df[(df["condition"] == c) & (df["method"] == m) & df["ok"]]
            vals.append(float(np.nanmean(d["coverage_u95"].astype(float))) if len(d) else math.nan)
        ax.bar(np.arange(len(conds)) + (j - (len(m_u) - 1) / 2) * width, vals, width,
               label=m, color=STYLE.get(m, {}).get("color"))
    ax.axhline(0.95, color="k", linestyle="--", linewidth=1, label="nominal 0.95")
    ax.set_xticks(np.arange(len(conds)), conds, rotation=45, ha="right")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("fraction of held-out targets with error ≤ u95")
    ax.set_xlabel("condition")
    ax.set_title("u95 coverage (mean over cells)")
    ax.legend(fontsize=8, loc="lower left")
    ax.grid(True, axis="y", alpha=0.3)
    return _save(fig, out, "u95_coverage.png")


def fig_crb(df, out, crb: dict | None):
    """Joint RMS error over the Cramér–Rao prediction, per condition (and the fixed-truth study)."""
    d = df[(df["method"] == "joint") & df["ok"]]
    has_cells = "crb_rms_mm" in d and d["crb_rms_mm"].notna().any()
    if not has_cells and crb is None:
        return None
    plt = _plt()
    n_panels = int(has_cells) + int(crb is not None)
    fig, axes = plt.subplots(1, n_panels, figsize=(6.2 * n_panels, 4.6), squeeze=False)
    axes = list(axes[0])
    if has_cells:
        ax = axes.pop(0)
        conds = [c for c in CONDITIONS if c in set(d["condition"])]
        ratios, emp, bound = [], [], []
        for c in conds:
            dc = d[(d["condition"] == c) & d["crb_rms_mm"].notna()]
            w = dc["n_heldout"].astype(float)
            e = math.sqrt(np.average(dc["rms_mm"] ** 2, weights=w))
            b = math.sqrt(np.average(dc["crb_rms_mm"] ** 2, weights=w))
            emp.append(e), bound.append(b), ratios.append(e / b)
        colors = ["tab:blue" if r <= 1.2 else "tab:red" for r in ratios]
        ax.bar(np.arange(len(conds)), ratios, color=colors)
        ax.axhline(1.0, color="k", linewidth=1)
        ax.axhline(1.2, color="k", linestyle="--", linewidth=1, label="goal: ≤ 1.2")
        ax.set_xticks(np.arange(len(conds)), conds, rotation=45, ha="right")
        ax.set_ylabel("joint RMS error / Cramér–Rao RMS (–)")
        ax.set_xlabel("condition (label: ratio and bound RMS; each cell's bound at its truth)")
        ax.set_title("Joint method efficiency, all conditions", fontsize=10)
        for i, (r, b) in enumerate(zip(ratios, bound, strict=False)):
            ax.text(i, r + 0.02, f"{r:.2f} ({b:.2f} mm)", ha="center", va="bottom", fontsize=6,
                    rotation=90)
        ax.set_ylim(0, max(1.6, max(ratios) * 1.35))
        ax.legend(fontsize=8)
        ax.grid(True, axis="y", alpha=0.3)
    if crb is not None:
        ax = axes.pop(0)
        pr = np.array(crb["per_target_predicted_rms_mm"])
        em = np.array(crb["per_target_empirical_rms_mm"])
        ax.scatter(pr, em, s=10, alpha=0.6, color="tab:blue", label="held-out target")
        lim = [0, 1.1 * max(pr.max(), em.max())]
        ax.plot(lim, lim, "k-", linewidth=1, label="= bound")
        ax.plot(lim, [1.2 * v for v in lim], "k--", linewidth=1, label="1.2 × bound")
        ax.set_xlim(lim), ax.set_ylim(lim)
        ax.set_xlabel("Cramér–Rao RMS error of the target (mm)")
        ax.set_ylabel(f"joint RMS error over {crb['n_ok']} noise draws (mm)")
        ax.set_title(f"Fixed truth ({crb.get('condition', 'default')}, cell seed "
                     f"{crb['config']['seed']}): ratio {crb['ratio']:.3f} "
                     f"[{crb['ratio_ci95'][0]:.3f}, {crb['ratio_ci95'][1]:.3f}]", fontsize=9)
        ax.legend(fontsize=8)
        ax.grid(True, alpha=0.3)
    return _save(fig, out, "joint_vs_cramer_rao.png")


def fig_fit_time(df, out, methods):
    d = df[df["ok"] & df["fit_s"].notna()]
    if d.empty:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    data = [d[d["method"] == m]["fit_s"].astype(float).clip(lower=1e-4).values for m in methods]
    ax.boxplot(data, showfliers=True, whis=(5, 95))
    ax.set_xticks(range(1, len(methods) + 1), methods)
    ax.set_yscale("log")
    ax.set_ylabel("fit time per cell (s, one worker process)")
    ax.set_xlabel("method")
    ax.set_title("Calibration time (all conditions; whiskers 5–95 %)")
    ax.grid(True, axis="y", which="both", alpha=0.3)
    return _save(fig, out, "fit_time.png")


def make_figures(results, out_dir, crb_json=None) -> list[Path]:
    """Write every figure that the results support, and tables.md; returns the paths."""
    df = read_results(results)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    methods = _methods(df)
    crb = json.loads(Path(crb_json).read_text()) if crb_json else None
    written = [fig_position(df, out, methods), *fig_sweeps(df, out, methods),
               fig_coverage(df, out, methods), fig_crb(df, out, crb),
               fig_fit_time(df, out, methods)]
    written = [p for p in written if p is not None]
    text = ["# Monte Carlo tables", ""]
    if "default" in set(df["condition"]):
        text += ["## Default condition (docs/spec.md §7 cell)", "",
                 format_headline(headline_table(df, "default", methods)), ""]
    text += ["## Mean held-out command error (mm) by condition", "",
             condition_table(df, methods), ""]
    reasons = df[~df["ok"]].groupby(["condition", "method"])["reason"].agg(
        lambda s: s.value_counts().index[0][:120]).reset_index() if (~df["ok"]).any() else None
    if reasons is not None:
        text += ["## Failures (most common reason)", "", "| condition | method | reason |",
                 "|---|---|---|"]
        text += [f"| {r.condition} | {r.method} | {r.reason} |" for r in reasons.itertuples()]
        text.append("")
    if crb is not None:
        text += ["## Fixed-truth Cramér–Rao study", "",
                 f"predicted RMS {crb['predicted_rms_mm']:.4f} mm, joint empirical RMS "
                 f"{crb['empirical_rms_mm']:.4f} mm over {crb['n_ok']} noise draws: ratio "
                 f"{crb['ratio']:.3f} (95 % bootstrap {crb['ratio_ci95'][0]:.3f}–"
                 f"{crb['ratio_ci95'][1]:.3f}); calibration part alone "
                 f"{crb['calibration_part_ratio']:.3f}", ""]
    tables = out / "tables.md"
    from calib.atomic import write_text_atomic
    write_text_atomic(tables, "\n".join(text))
    written.append(tables)
    return written
