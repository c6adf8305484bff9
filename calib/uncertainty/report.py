"""The uncertainty report: one self-contained HTML page (PNG plots inlined as base64) and
``summary.json``.

Order of the page: the verdict first ("95 % of grasps within X mm over the workspace" and
go/no-go), then the parameters with Laplace and MCMC intervals, the residuals per observation
(outliers marked), a corner plot of the key parameters, the grasp-error maps (0/75/150 mm), the
identifiability summary, the comparison with the paper's methods on the same data, the
recommended next touches, and the MCMC diagnostics.
"""
from __future__ import annotations

import logging
import base64
import html
import io
import math
from pathlib import Path

import numpy as np

from calib.atomic import dumps_json, refused_by_the_disk, write_texts_atomic

log = logging.getLogger(__name__)

PLOTS = ("intervals", "residuals", "corner", "maps", "next_touches", "paper", "mcmc_trace")


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    import matplotlib.pyplot as plt
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_intervals(res):
    plt = _plt()
    P = res.summary["parameters"]
    n = len(P)
    fig, ax = plt.subplots(figsize=(7.5, 0.28 * n + 1.2))
    for i, p in enumerate(P):
        y = n - 1 - i
        ax.plot([-1.96, 1.96], [y + 0.12] * 2, color="tab:blue", lw=3, solid_capstyle="butt",
                label="Laplace 95 %" if i == 0 else None)
        if "mcmc_95" in p:
            s = p["laplace_std"]
            lo, hi = (v / s for v in p["mcmc_95"])
            ax.plot([lo, hi], [y - 0.12] * 2, color="tab:red" if p["flags"] else "tab:orange",
                    lw=3, solid_capstyle="butt", label="MCMC 95 %" if i == 0 else None)
            ax.plot([p["mcmc_median"] / s], [y - 0.12], "k|")
    ax.set_yticks(range(n))
    ax.set_yticklabels([p["name"] + (" ⚑" if p["flags"] else "") for p in reversed(P)], fontsize=8)
    ax.axvline(0, color="0.5", lw=0.5)
    ax.set_xlabel("perturbation around the estimate, in Laplace σ (red: flagged)")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title("95 % intervals: Laplace vs MCMC")
    return fig


def plot_residuals(res):
    from calib import chi2
    plt = _plt()
    R = res.residuals
    kinds = [k for k in ("touch", "pixel", "camera_xyz") if any(r["type"] == k for r in R)]
    fig, axes = plt.subplots(1 + len(kinds), 1, figsize=(9, 2.4 * (1 + len(kinds))), sharex=True)
    ax = axes[0]
    colors = {"touch": "tab:blue", "pixel": "tab:green", "camera_xyz": "tab:purple"}
    dofs = {"touch": 3, "pixel": 2, "camera_xyz": 3}
    for k in kinds:
        rr = [r for r in R if r["type"] == k]
        x = [r["observation"] for r in rr]
        ax.plot(x, [r["whitened_norm"] for r in rr], "o", ms=3, color=colors[k], label=k)
        ax.axhline(math.sqrt(chi2.ppf(0.999, dofs[k]) * max(res.ctx.sigma2_hat, 1.0)),
                   color=colors[k], ls=":", lw=0.8)
    out = [r for r in R if r["outlier"]]
    if out:
        ax.plot([r["observation"] for r in out], [r["whitened_norm"] for r in out], "x", ms=9,
                color="red", mew=2, label=f"outlier ({len(out)}, excluded)")
    ax.set_yscale("log")
    ax.set_ylabel("whitened norm")
    ax.legend(fontsize=7, ncol=4)
    ax.set_title("Residual per observation (dotted: 99.9 % outlier threshold)")
    for ax, k in zip(axes[1:], kinds, strict=False):
        rr = [r for r in R if r["type"] == k]
        x = np.array([r["observation"] for r in rr])
        comp = np.array([r["residual"] for r in rr])
        names = ["x", "y", "z"] if comp.shape[1] == 3 else ["u", "v"]
        for c in range(comp.shape[1]):
            ax.plot(x, comp[:, c], ".", ms=4, label=names[c])
        flag = np.array([r["outlier"] for r in rr])
        if flag.any():
            ax.plot(x[flag], np.abs(comp[flag]).max(axis=1), "x", color="red", ms=9, mew=2)
        ax.axhline(0, color="0.5", lw=0.5)
        ax.set_ylabel(f"{k} ({'px' if k == 'pixel' else 'mm'})")
        ax.legend(fontsize=7, ncol=3)
    axes[-1].set_xlabel("observation index in the session")
    return fig


def plot_corner(res, keys):
    plt = _plt()
    from calib.uncertainty.analysis import display_unit
    ctx = res.ctx
    k = len(keys)
    fig, axes = plt.subplots(k, k, figsize=(1.8 * k + 1, 1.8 * k + 1))
    Sigma = ctx.cov_laplace
    names = [ctx.names[i] for i in keys]
    scale = np.array([display_unit(n)[1] for n in names])
    X = res.dtheta_samples[:, keys] * scale if res.dtheta_samples is not None else None
    S = Sigma[np.ix_(keys, keys)] * np.outer(scale, scale)
    t = np.linspace(0, 2 * np.pi, 100)
    r95 = math.sqrt(5.991)
    for i in range(k):
        for j in range(k):
            ax = axes[i, j]
            if j > i:
                ax.axis("off")
                continue
            if i == j:
                sd = math.sqrt(S[i, i])
                xs = np.linspace(-4 * sd, 4 * sd, 200)
                if X is not None:
                    ax.hist(X[:, i], bins=40, density=True, color="tab:orange", alpha=0.7)
                ax.plot(xs, np.exp(-0.5 * (xs / sd) ** 2) / (sd * math.sqrt(2 * math.pi)),
                        color="tab:blue")
                ax.set_yticks([])
            else:
                if X is not None:
                    sub = X[:: max(1, len(X) // 3000)]
                    ax.plot(sub[:, j], sub[:, i], ".", ms=1, color="tab:orange", alpha=0.3)
                C2 = S[np.ix_([j, i], [j, i])]
                Lc = np.linalg.cholesky(C2 + 1e-30 * np.eye(2))
                e = Lc @ np.vstack([np.cos(t), np.sin(t)]) * r95
                ax.plot(e[0], e[1], color="tab:blue", lw=1)
            if i == k - 1:
                ax.set_xlabel(f"{names[j]}\n({display_unit(names[j])[0]})", fontsize=7)
            else:
                ax.set_xticklabels([])
            if j == 0 and i > 0:
                ax.set_ylabel(f"{names[i]}\n({display_unit(names[i])[0]})", fontsize=7)
            elif j > 0:
                ax.set_yticklabels([])
            ax.tick_params(labelsize=6)
    fig.suptitle("Key parameters (largest effect on the worst grasp point): MCMC samples "
                 "(orange) and Laplace 95 % ellipses (blue), perturbations around the estimate",
                 fontsize=9)
    return fig


def _touch_belt_points(ctx):
    s, st, p = ctx.session, ctx.state, ctx.problem
    t = s.touches
    if len(t) == 0:
        return np.zeros((0, 3))
    counts = p._counts(t.encoder, t.target)
    return np.column_stack([st.targets[t.target, 0] + st.f * counts, st.targets[t.target, 1],
                            t.height_mm])


def plot_maps(res):
    plt = _plt()
    g = res.grid
    maps = [("Laplace", res.laplace_map.u95_mm)]
    if res.mcmc_map is not None:
        maps.append(("MCMC", res.mcmc_map.u95_mm))
    vmax = max(float(np.nanmax(m)) for _, m in maps)
    H = len(g.heights_mm)
    fig, axes = plt.subplots(H, len(maps), figsize=(6.2 * len(maps), 2.8 * H + 0.6),
                             squeeze=False)
    touches = _touch_belt_points(res.ctx)
    nxt = res.next_best["touches"]
    ext = [g.x_mm[0], g.x_mm[-1], g.y_mm[0], g.y_mm[-1]]
    for c, (title, u) in enumerate(maps):
        img = g.to_image(u)
        for ih, h in enumerate(g.heights_mm):
            ax = axes[ih, c]
            im = ax.imshow(img[ih], origin="lower", extent=ext, aspect="auto", vmin=0, vmax=vmax,
                           cmap="viridis")
            w = np.nanargmax(img[ih])
            wy, wx = np.unravel_index(w, img[ih].shape)
            ax.plot(g.x_mm[wx], g.y_mm[wy], "r^", ms=7)
            near = np.abs(touches[:, 2] - h) < 40 if len(touches) else []
            if len(touches):
                ax.plot(touches[near, 0], touches[near, 1], "w.", ms=4)
            if c == 0:
                for n_, tt in enumerate(nxt, 1):
                    if abs(tt["height_mm"] - h) < 40:
                        ax.plot(tt["belt_x_mm"], tt["belt_y_mm"], "o", mfc="none", mec="red", ms=10)
                        ax.annotate(str(n_), (tt["belt_x_mm"], tt["belt_y_mm"]), color="red",
                                    fontsize=8, xytext=(5, 5), textcoords="offset points")
            ax.set_title(f"{title}: u95 at height {h:g} mm (worst {np.nanmax(img[ih]):.2f} mm)",
                         fontsize=9)
            ax.set_ylabel("belt y (mm)", fontsize=8)
            ax.tick_params(labelsize=7)
        axes[-1, c].set_xlabel("belt x where grasped (mm)", fontsize=8)
    fig.colorbar(im, ax=axes, shrink=0.6, label="95 % grasp error radius (mm)")
    fig.suptitle("Grasp-error maps (▲ worst point, · session touches within 40 mm of the height,"
                 " ○ recommended touches)", fontsize=9)
    return fig


def plot_next_touches(res):
    plt = _plt()
    nb = res.next_best
    fig, ax = plt.subplots(figsize=(6.5, 3.2))
    ys = [nb["worst_u95_mm_before"]] + [t["worst_u95_mm_after"] for t in nb["touches"]]
    ax.plot(range(len(ys)), ys, "o-", color="tab:red", label="next-best (greedy, predicted)")
    rnd = nb.get("random_predicted")
    if rnd:
        R = np.array(rnd)
        ax.fill_between(range(R.shape[1]), R.min(0), R.max(0), color="0.7", alpha=0.5,
                        label=f"{len(R)} random draws (predicted)")
        ax.plot(range(R.shape[1]), np.median(R, 0), color="0.4", ls="--")
    if nb.get("dopt_predicted"):
        ax.plot(range(len(nb["dopt_predicted"])), nb["dopt_predicted"], "s:", color="tab:blue",
                label="D-optimal (predicted)")
    ax.set_xlabel("touches added")
    ax.set_ylabel("worst u95 over the map (mm)")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8)
    ax.set_title("How much the next touches help")
    return fig


def plot_paper(res):
    plt = _plt()
    M = res.paper["methods"]
    names = [m for m in M if "map_cmd_diff_mm" in M[m]]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3))
    a = [M[m].get("sight_to_touch_rms_mm") or np.nan for m in names]
    axes[0].bar(names, a, color=["tab:red" if m == "joint" else "tab:gray" for m in names])
    axes[0].set_ylabel("mm")
    axes[0].set_title("sighting → touch RMS (in-sample)", fontsize=9)
    if any("true_map_error_mm" in M[m] for m in names):
        b = [M[m]["true_map_error_mm"]["max"] for m in names]
        axes[1].set_title("true worst error over the map (simulation)", fontsize=9)
    else:
        b = [M[m]["map_cmd_diff_mm"]["p95"] for m in names]
        axes[1].set_title("p95 command difference to joint over the map", fontsize=9)
    axes[1].bar(names, b, color=["tab:red" if m == "joint" else "tab:gray" for m in names])
    axes[1].axhline(res.summary["verdict"]["worst_u95_mm"], color="k", ls=":", lw=1,
                    label="joint worst u95")
    axes[1].legend(fontsize=7)
    for ax in axes:
        ax.set_yscale("log")
        ax.tick_params(labelsize=8)
    return fig


def plot_trace(res):
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(9, 2.8))
    run = res.run
    if run is None:
        for ax in axes:
            ax.text(0.5, 0.5, "MCMC not run", ha="center")
        return fig
    lp = run.log_prob
    axes[0].plot(lp, color="k", alpha=0.08, lw=0.5)
    axes[0].axvline(run.burn, color="red", ls=":", label="burn-in")
    axes[0].set_ylim(np.percentile(lp, 0.5), lp.max() + 1)
    axes[0].set_xlabel("step")
    axes[0].set_ylabel("log posterior")
    axes[0].legend(fontsize=7)
    axes[1].bar(range(len(run.tau)), run.tau, color="tab:gray")
    axes[1].axhline(run.n_steps / 50, color="red", ls=":", label="chain length / 50")
    axes[1].set_xlabel("parameter")
    axes[1].set_ylabel("τ (steps)")
    axes[1].legend(fontsize=7)
    return fig


CSS = """body{font-family:system-ui,Segoe UI,Helvetica,Arial,sans-serif;max-width:1150px;margin:auto;
padding:1em;color:#222}h1{font-size:1.5em}h2{border-bottom:1px solid #ccc;margin-top:1.6em}
.verdict{font-size:1.35em;padding:.6em 1em;border-radius:6px}.go{background:#e3f6e3}
.nogo{background:#fbe3e3}.warn{background:#fff4d6;padding:.4em .8em;border-radius:4px}
table{border-collapse:collapse;font-size:.85em}td,th{border:1px solid #ddd;padding:2px 6px;
text-align:right}th{background:#f3f3f3}td.l{text-align:left}img{max-width:100%}
.flag{color:#b00}"""


def _f(v, nd=3):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return f"{v:.{nd}f}"


def _verdict_section(s) -> list:
    """Warnings, MCMC state, worst and median u95 per height, notes."""
    e, v = html.escape, s["verdict"]
    out = []
    for w in s.get("warnings") or []:
        out.append(f"<p class='warn'><b>Warning:</b> {e(w)}</p>")
    if s.get("mcmc_text"):
        cls = "" if (s.get("mcmc") or {}).get("converged") else " class='warn'"
        out.append(f"<p{cls}>{e(s['mcmc_text'])}</p>")
    out.append("<table><tr><th>height (mm)</th><th>worst u95 (mm)</th><th>median u95 (mm)</th>"
               "<th>Laplace worst (mm)</th><th>map points</th></tr>")
    for h, d in v["per_height_mm"].items():
        out.append(f"<tr><td>{h}</td><td>{_f(d['worst_u95_mm'])}</td><td>"
                   f"{_f(d['median_u95_mm'])}</td><td>{_f(d['laplace_worst_u95_mm'])}</td>"
                   f"<td>{d['n_points']}</td></tr>")
    out.append("</table>")
    out.append("<ul>" + "".join(f"<li>{e(n)}</li>" for n in s["notes"]) + "</ul>")

    return out


def _parameter_table(s) -> list:
    """The parameters section: estimate, Laplace and MCMC intervals, flags."""
    e = html.escape
    out = []
    out.append("<h2 id='parameters'>Parameters with 95 % intervals</h2>")
    out.append(f"<p>σ̂² = {_f(s['sigma2_hat'])} on {s['dof']} degrees of freedom. Intervals are "
               f"perturbations around the estimate. Flagged: {len(s['flagged_parameters'])} of "
               f"{len(s['parameters'])}.</p>")
    out.append("<table><tr><th>parameter</th><th>estimate</th><th>unit</th><th>Laplace σ</th>"
               "<th>Laplace 95 %</th><th>MCMC 95 %</th><th>width ratio</th><th>prior σ</th>"
               "<th class='l'>flags</th></tr>")
    for p in s["parameters"]:
        est = "—" if p["estimate"] is None else (f"{p['estimate']:.7f}" if p["name"] ==
                                                 "encoder.scale" else f"{p['estimate']:.4f}")
        mc = "—" if "mcmc_95" not in p else f"[{p['mcmc_95'][0]:+.4f}, {p['mcmc_95'][1]:+.4f}]"
        out.append(f"<tr><td class='l'>{e(p['name'])}</td><td>{est}</td><td>{e(p['unit'])}</td>"
                   f"<td>{p['laplace_std']:.4f}</td><td>±{p['laplace_95'][1]:.4f}</td><td>{mc}</td>"
                   f"<td>{_f(p.get('width_ratio'), 2)}</td><td>{_f(p.get('prior_std'), 3)}</td>"
                   f"<td class='l flag'>{e('; '.join(p['flags']))}</td></tr>")
    out.append("</table>")
    return out


def _plots_section(s, images) -> list:
    """The plots with their captions."""
    e = html.escape
    out = []
    for key, title in (("intervals", "Laplace vs MCMC intervals"),
                       ("residuals", "Residuals per observation"),
                       ("corner", "Corner plot of the key parameters"),
                       ("maps", "Grasp-error maps")):
        if key == "residuals":
            r = s["residuals"]
            out.append(f"<h2 id='residuals'>{title}</h2><p>{r['n_observations']} observations, "
                       f"{r['n_outliers']} flagged as outliers by the fit and excluded"
                       + ("" if not r["outliers"] else ": " + ", ".join(
                           f"obs {o['observation']} ({o['type']} {e(o['target'])})"
                           for o in r["outliers"][:20])) + ".</p>")
        elif key == "corner":
            out.append(f"<h2 id='corner'>{title}</h2>")
        elif key == "maps":
            m = s["map"]
            out.append(f"<h2 id='maps'>{title}</h2><p>Lumps sighted under the camera (belt x "
                       f"{m['sighting_belt_x_mm']:.0f} mm) and grasped at belt x "
                       f"{m['belt_x_range_mm'][0]:.0f}…{m['belt_x_range_mm'][1]:.0f} mm, y "
                       f"{m['belt_y_range_mm'][0]:.0f}…{m['belt_y_range_mm'][1]:.0f} mm (the "
                       f"session's targets), heights {', '.join(f'{h:g}' for h in m['heights_mm'])}"
                       f" mm; {m['reachable_points']} reachable points (joints ≥ "
                       f"{m['joint_margin_deg']:g}° inside their range). u95 = radius holding "
                       f"95 % of grasp errors, sighting noise included.</p>")
        out.append(f"<img id='plot-{key}' alt='{key}' src='data:image/png;base64,{images[key]}'>")
    return out


def _identifiability_section(s) -> list:
    """Condition number, loose directions, priors that carry, gauge."""
    e = html.escape
    out = []
    out.append("<h2 id='identifiability'>Identifiability</h2>")
    ident = s["identifiability"] or {}
    out.append(f"<p>Condition number (typical units): {_f(ident.get('condition_number'), 1)}.</p>")
    dirs = ident.get("directions") or []
    if dirs:
        out.append("<table><tr><th class='l'>kind</th><th>σ (typical units)</th>"
                   "<th class='l'>direction</th></tr>")
        for d in dirs:
            out.append(f"<tr><td class='l'>{e(d['kind'])}</td><td>"
                       f"{_f(d.get('std_typical_units'), 2)}</td><td class='l'>{e(d['words'])}"
                       f"</td></tr>")
        out.append("</table>")
    for d in ident.get("unidentified") or []:
        out.append(f"<p class='warn'>Not identified by the data or the priors: {e(d['words'])}"
                   "</p>")
    pd = ident.get("prior_dominated") or []
    if pd:
        out.append("<p>Priors carry (data σ > ½ prior σ): " + ", ".join(
            f"{e(x['name'])} (data σ {x['data_std']:.3g}, prior σ {x['prior_std']:.3g})"
            for x in pd) + ".</p>")
    for n, why in (ident.get("gauge_fixed") or {}).items():
        out.append(f"<p>Gauge: {e(n)} fixed — {e(why)}.</p>")
    return out


def _paper_section(res, images) -> list:
    """The paper's methods on the same data."""
    e = html.escape
    out = []
    out.append("<h2 id='paper'>The paper's methods on the same data</h2>")
    out.append("<table><tr><th class='l'>method</th><th>sighting→touch RMS (mm)</th>"
               "<th>cmd diff to joint, median / p95 / max (mm)</th>"
               "<th>share of map outside joint u95</th><th>true worst map error (mm)</th></tr>")
    for m, d in res.paper["methods"].items():
        if "map_cmd_diff_mm" not in d:
            out.append(f"<tr><td class='l'>{e(m)}</td><td colspan=4 class='l'>"
                       f"{e(d.get('error', ''))}</td></tr>")
            continue
        c = d["map_cmd_diff_mm"]
        tr = d.get("true_map_error_mm")
        out.append(f"<tr><td class='l'>{e(m)}</td><td>{_f(d['sight_to_touch_rms_mm'])}</td><td>"
                   f"{c['median']:.3f} / {c['p95']:.3f} / {c['max']:.3f}</td><td>"
                   f"{d['share_outside_joint_u95']:.0%}</td><td>"
                   f"{_f(tr['max']) if tr else '—'}</td></tr>")
    out.append("</table>")
    for m, n in res.paper.get("notes", {}).items():
        out.append(f"<p>{e(m)}: {e(n)}</p>")
    out.append(f"<img id='plot-paper' alt='paper' src='data:image/png;base64,{images['paper']}'>")
    return out


def _next_section(s, images) -> list:
    """The recommended next touches."""
    e = html.escape
    out = []
    nb = s["next_best"]
    out.append("<h2 id='next'>Recommended next touches</h2>")
    out.append(f"<p>For each: put a target at the belt y and height below, let the camera see it "
               f"at belt x ≈ {s['map']['sighting_belt_x_mm']:.0f} mm, and touch it when the belt "
               f"has carried it to the belt x below (criterion: {e(nb['criterion'])}, "
               f"{nb['n_candidates']} candidates). Predicted worst bound "
               f"{nb['worst_u95_mm_before']:.3f} → {nb['worst_u95_mm_after']:.3f} mm after "
               f"{len(nb['touches'])} touches.</p>")
    out.append("<table><tr><th>#</th><th>belt x (mm)</th><th>belt y (mm)</th><th>height (mm)</th>"
               "<th>robot TCP (mm)</th><th>counts after sighting</th><th>worst u95 after (mm)</th>"
               "<th>gain (mm)</th></tr>")
    for i, t in enumerate(nb["touches"], 1):
        tcp = ", ".join(f"{v:.1f}" for v in t["tcp_robot_mm"])
        out.append(f"<tr><td>{i}</td><td>{t['belt_x_mm']:.0f}</td><td>{t['belt_y_mm']:.0f}</td>"
                   f"<td>{t['height_mm']:g}</td><td>({tcp})</td><td>{t['counts_after_sighting']}"
                   f"</td><td>{t['worst_u95_mm_after']:.3f}</td><td>{t['gain_mm']:.3f}</td></tr>")
    out.append("</table>")
    out.append(f"<img id='plot-next_touches' alt='next touches' "
               f"src='data:image/png;base64,{images['next_touches']}'>")
    return out


def _mcmc_section(s, images) -> list:
    """Sampler diagnostics and timings."""
    out = []
    out.append("<h2 id='mcmc'>MCMC diagnostics</h2>")
    d = s.get("mcmc")
    if d:
        out.append(f"<p>{d['n_walkers']} walkers × {d['n_steps']} steps, τ max "
                   f"{d['tau_max_steps']:.1f} steps ({_f(d['steps_per_tau'], 0)} τ), acceptance "
                   f"{d['acceptance_mean']:.2f} (min {d['acceptance_min']:.2f}), burn-in "
                   f"{d['burn_in_steps']}, thin {d['thin']}, {d['n_samples']} samples, "
                   f"{d['seconds']:.1f} s. Targets marginalised analytically (touch/camera_xyz) "
                   f"or profiled with a Laplace term (pixels).</p>")
    out.append(f"<img id='plot-mcmc_trace' alt='mcmc trace' "
               f"src='data:image/png;base64,{images['mcmc_trace']}'>")
    t = s.get("timings_s") or {}
    out.append("<p style='color:#888'>timings (s): " + ", ".join(f"{k} {v}" for k, v in t.items())
               + "</p></body></html>")
    return out


def render_html(res, images: dict) -> str:
    s = res.summary
    v = s["verdict"]
    e = html.escape
    out = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>sortcal uncertainty"
           f"</title><style>{CSS}</style></head><body>",
           "<h1>sortcal uncertainty report</h1>",
           f"<div class='verdict {'go' if v['go'] else 'nogo'}' id='verdict'><b>{e(v['headline'])}"
           f"</b><br>{e(v['decision'])}</div>"]
    out += _verdict_section(s)
    out += _parameter_table(s)
    out += _plots_section(s, images)
    out += _identifiability_section(s)
    out += _paper_section(res, images)
    out += _next_section(s, images)
    out += _mcmc_section(s, images)
    return "\n".join(out)


def write_report(res, directory) -> dict:
    """Write ``index.html`` and ``summary.json`` into ``directory``; returns their paths."""
    from calib.calfile import _jsonable
    from calib.uncertainty.analysis import key_parameters
    d = Path(directory)
    with refused_by_the_disk(d, "--report"):
        d.mkdir(parents=True, exist_ok=True)
    images = {"intervals": _png(plot_intervals(res)), "residuals": _png(plot_residuals(res)),
              "corner": _png(plot_corner(res, key_parameters(res.ctx, res.laplace_map))),
              "maps": _png(plot_maps(res)), "next_touches": _png(plot_next_touches(res)),
              "paper": _png(plot_paper(res)), "mcmc_trace": _png(plot_trace(res))}
    page = render_html(res, images)
    summary = dumps_json(_jsonable(res.summary)) + "\n"
    write_texts_atomic({d / "index.html": page, d / "summary.json": summary})   # both or neither
    return {"html": str(d / "index.html"), "summary": str(d / "summary.json")}
