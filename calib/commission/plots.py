"""Figures of the commissioning page, rendered on the server (matplotlib, Agg).

- :func:`belt_diagram`: the belt seen from above (x along the travel, y across), the camera's
  view, the reachable workspace, where to place the next target and where to touch it;
- :func:`error_maps`: the 95 % grasp-error bound over the workspace, one panel per height;
- :func:`bound_history`: the worst bound against the number of touches.

Each returns the figure's bytes (SVG or PNG). Units: mm, belt coordinates (docs/spec.md §1).
"""
from __future__ import annotations

import functools
import io
import logging
import threading

import numpy as np

log = logging.getLogger(__name__)
_PYPLOT = threading.Lock()     # pyplot keeps global state: one figure at a time per process


def _one_at_a_time(fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with _PYPLOT:
            return fn(*args, **kwargs)
    return wrapper


def _figure(w, h):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt.subplots(figsize=(w, h))


def _save(fig, fmt: str) -> bytes:
    import matplotlib.pyplot as plt
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, bbox_inches="tight", dpi=90)
    plt.close(fig)
    return buf.getvalue()


@_one_at_a_time
def belt_diagram(advice, layout) -> bytes:
    """SVG: belt band, camera view, workspace at height 0, the next place, sightings, touches."""
    from matplotlib.patches import Rectangle
    wmap, doc = advice.wmap, advice.document()
    grid = wmap.grid
    fig, ax = _figure(9, 3.2)
    x_cam = grid.x_seen_mm
    lo, hi = x_cam - 700, float(grid.x_mm.max()) + 100
    y0 = layout.belt_edges(advice.basis.calibration.belt_to_robot)[0]
    ax.add_patch(Rectangle((lo, y0), hi - lo, layout.belt_width_mm, color="#dddddd", zorder=0))
    ax.add_patch(Rectangle((x_cam - 350, y0), 700, layout.belt_width_mm, fill=False,
                           ec="tab:blue", ls="--", label="camera view"))
    reach = grid.mask[0].any(axis=0)
    if reach.any():
        xs = grid.x_mm[reach]
        ax.add_patch(Rectangle((xs.min(), y0), xs.max() - xs.min(), layout.belt_width_mm,
                               fill=False, ec="tab:green", label="workspace"))
    ax.annotate("", xy=(lo + 300, y0 - 40), xytext=(lo, y0 - 40),
                arrowprops={"arrowstyle": "->"})
    ax.text(lo, y0 - 90, "belt travel (x)", fontsize=8)
    if "place" in doc:
        y = doc["place"]["y_belt_mm"]
        ax.plot([x_cam - 550], [y], "s", ms=10, color="tab:orange", label="place the target")
        ax.text(x_cam - 550, y + 30, f"{doc['place']['height_mm']:.0f} mm block", fontsize=8)
        sights = doc.get("sight_x_belt_mm") or []
        if sights:
            ax.plot(sights, [y] * len(sights), "o", ms=8, mfc="none", mew=2, color="tab:blue",
                    label="sight here")
        xs = doc["touch_x_belt_mm"]
        ax.plot(xs, [y] * len(xs), "x", ms=12, mew=3, color="tab:red", label="touch here")
        for i, x in enumerate(xs, 1):
            ax.text(x, y + 30, f"{i}: x {x:.0f}", fontsize=8, ha="center")
    ax.set_xlim(lo, hi)
    ax.set_ylim(y0 - 120, y0 + layout.belt_width_mm + 60)
    ax.set_xlabel("belt x (mm)")
    ax.set_ylabel("belt y (mm)")
    ax.set_title("done: within the tolerance" if doc["status"] == "done" else "next step")
    ax.legend(loc="upper left", fontsize=7, ncol=4)
    return _save(fig, "svg")


@_one_at_a_time
def error_maps(advice) -> bytes:
    """PNG: the worst-case 95 % grasp-error bound over belt (x, y), one panel per height."""
    import matplotlib.pyplot as plt
    grid, wmap = advice.wmap.grid, advice.wmap
    img = grid.to_image(wmap.u95_mm)
    n = len(grid.heights_mm)
    fig, axes = plt.subplots(n, 1, figsize=(8, 2.0 * n), sharex=True, squeeze=False)
    vmax = float(np.nanmax(img)) if np.isfinite(img).any() else 1.0
    extent = [grid.x_mm[0], grid.x_mm[-1], grid.y_mm[0], grid.y_mm[-1]]
    title = "95 % grasp-error bound (mm)" + ("" if advice.basis.fitted else
                                              " under the layout priors (no fit yet)")
    for ax, h, im in zip(axes[:, 0], grid.heights_mm, img, strict=False):
        art = ax.imshow(im, origin="lower", extent=extent, aspect="auto", vmin=0, vmax=vmax,
                        cmap="viridis")
        ax.set_ylabel(f"y (mm)\nheight {h:.0f}")
    axes[0, 0].set_title(title)
    axes[-1, 0].set_xlabel("belt x (mm)")
    fig.colorbar(art, ax=axes[:, 0].tolist(), label="u95 (mm)")
    return _save(fig, "png")


@_one_at_a_time
def bound_history(history: list, tolerance_mm: float) -> bytes:
    """SVG: worst bound (mm) against touches; ``history`` [{"touches", "worst_u95_mm"}]."""
    fig, ax = _figure(5, 3)
    pts = [(h["touches"], h["worst_u95_mm"]) for h in history if h.get("worst_u95_mm") is not None]
    if pts:
        t, w = zip(*pts, strict=True)
        ax.plot(t, w, "o-")
    ax.axhline(tolerance_mm, color="tab:red", ls="--", label=f"tolerance {tolerance_mm} mm")
    ax.set_xlabel("touches")
    ax.set_ylabel("worst u95 (mm)")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    ax.set_title("worst bound over the workspace")
    return _save(fig, "svg")
