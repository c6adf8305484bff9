"""Tables of a study's results (pandas DataFrames from :func:`studies.montecarlo.store.read_results`)."""
from __future__ import annotations

import io
import math

import numpy as np

from studies.montecarlo.conditions import ALL_METHODS, CONDITIONS


def headline_table(df, condition: str = "default", methods=ALL_METHODS) -> list[dict]:
    """Per method on one condition: cells, failures, pooled mean/p95/max error, RMS, fit time,
    u95 coverage. mean = mean of the cells' means; p95 = median over cells of the cell's p95
    (and the 95th percentile of cell p95s); max = the largest error seen."""
    out = []
    d = df[df["condition"] == condition]
    for m in methods:
        dm = d[d["method"] == m]
        if dm.empty:
            continue
        ok = dm[dm["ok"]]
        n_w = ok["n_heldout"].astype(float)
        row = {"method": m, "cells": int(len(dm)), "failed": int((~dm["ok"]).sum())}
        if len(ok):
            row.update(
                mean_mm=float(np.average(ok["mean_mm"], weights=n_w)),
                p95_mm=float(ok["p95_mm"].median()),
                p95_cells_p95_mm=float(np.percentile(ok["p95_mm"], 95)),
                max_mm=float(ok["max_mm"].max()),
                rms_mm=float(np.sqrt(np.average(ok["rms_mm"] ** 2, weights=n_w))),
                fit_s=float(ok["fit_s"].mean()),
                coverage_u95=(float(np.nanmean(ok["coverage_u95"].astype(float)))
                              if ok["coverage_u95"].notna().any() else None))
            if m == "joint" and "crb_rms_mm" in ok and ok["crb_rms_mm"].notna().any():
                c = ok[ok["crb_rms_mm"].notna()]
                w = c["n_heldout"].astype(float)
                row["crb_rms_mm"] = float(np.sqrt(np.average(c["crb_rms_mm"] ** 2, weights=w)))
                row["rms_over_crb"] = float(np.sqrt(np.average(c["rms_mm"] ** 2, weights=w))
                                            / row["crb_rms_mm"])
        out.append(row)
    return out


def format_headline(rows: list[dict]) -> str:
    """Markdown table of :func:`headline_table`."""
    buf = io.StringIO()
    buf.write("| method | cells | failed | mean mm | p95 mm (median cell) | max mm | RMS mm "
              "| fit s | u95 coverage |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|\n")

    def f(v, fmt="{:.3f}"):
        return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v)

    for r in rows:
        buf.write(f"| {r['method']} | {r['cells']} | {r['failed']} | {f(r.get('mean_mm'))} | "
                  f"{f(r.get('p95_mm'))} | {f(r.get('max_mm'))} | {f(r.get('rms_mm'))} | "
                  f"{f(r.get('fit_s'), '{:.3f}')} | {f(r.get('coverage_u95'), '{:.3f}')} |\n")
    return buf.getvalue()


def condition_table(df, methods=ALL_METHODS) -> str:
    """Markdown: mean error (mm) per condition × method, failures in brackets."""
    buf = io.StringIO()
    buf.write("| condition | varies | " + " | ".join(methods) + " |\n")
    buf.write("|---|---|" + "---:|" * len(methods) + "\n")
    for cond in [c for c in CONDITIONS if c in set(df["condition"])]:
        d = df[df["condition"] == cond]
        cells = []
        for m in methods:
            dm = d[d["method"] == m]
            ok = dm[dm["ok"]]
            if dm.empty:
                cells.append("")
                continue
            txt = (f"{np.average(ok['mean_mm'], weights=ok['n_heldout'].astype(float)):.3f}"
                   if len(ok) else "–")
            nf = int((~dm["ok"]).sum())
            cells.append(txt + (f" ({nf} failed)" if nf else ""))
        buf.write(f"| {cond} | {CONDITIONS[cond][0]} | " + " | ".join(cells) + " |\n")
    return buf.getvalue()
