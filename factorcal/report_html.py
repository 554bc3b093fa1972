"""A self-contained HTML (and Markdown) report of a ``factorcal-result/1`` file.

``write_report(result_dir)`` reads only ``result_dir/result.yaml`` (so it works on a result
written anywhere) and writes ``report.html`` -- one file, figures embedded as base64 PNG, no
external resources -- and ``report.md`` with the same numbers, whose figures are the
``report_*.png`` files written beside it. Every file is written atomically (temp + rename).
"""

from __future__ import annotations

import base64
import functools
import html
import io
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from .files import write_atomic
from .parallel import map_forked

#: 95 % two-sided bound of a normal variable, in sigmas.
Z95 = 1.96
#: Image size assumed for the pixel-error map when the result does not give one.
DEFAULT_IMAGE_SIZE = (640, 480)
PARAM_LABELS = ("rx", "ry", "rz", "tx", "ty", "tz")


# ---------------------------------------------------------------------------------------------
# pure maths
# ---------------------------------------------------------------------------------------------

def skew(q: np.ndarray) -> np.ndarray:
    """[q]x for q of shape (..., 3): shape (..., 3, 3)."""
    q = np.asarray(q, dtype=float)
    z = np.zeros(q.shape[:-1])
    x, y, w = q[..., 0], q[..., 1], q[..., 2]
    return np.stack([np.stack([z, -w, y], -1),
                     np.stack([w, z, -x], -1),
                     np.stack([-y, x, z], -1)], -2)


def pixel_point_covariance(matrix, covariance, spacing, spacing_std, u, v) -> np.ndarray:
    """Covariance (..., 3, 3) of p = T [s_u u, s_v v, 0] in T's parent frame, first order.

    ``matrix`` is T (4x4, parent <- image), ``covariance`` the 6x6 of delta in T = T_est Exp(delta)
    (GTSAM order [rot rad; trans length unit]); ``spacing`` (s_u, s_v) and ``spacing_std`` are
    taken independent of the pose. dp/ddelta = [-R [q]x, R], dp/ds_u = R e_x u, dp/ds_v = R e_y v.
    """
    T = np.asarray(matrix, dtype=float)
    C = np.asarray(covariance, dtype=float)
    R = T[:3, :3]
    su, sv = (float(s) for s in spacing)
    ssu, ssv = (float(s) for s in spacing_std)
    u, v = np.broadcast_arrays(np.asarray(u, dtype=float), np.asarray(v, dtype=float))
    q = np.stack([su * u, sv * v, np.zeros_like(u)], -1)
    J = np.concatenate([-R @ skew(q), np.broadcast_to(R, q.shape[:-1] + (3, 3))], -1)
    cov = J @ C @ np.swapaxes(J, -1, -2)
    ex, ey = R[:, 0], R[:, 1]
    cov = cov + (ssu * u)[..., None, None] ** 2 * np.outer(ex, ex) \
        + (ssv * v)[..., None, None] ** 2 * np.outer(ey, ey)
    return cov


def pixel_error_sigma(matrix, covariance, spacing, spacing_std, u, v) -> np.ndarray:
    """1-sigma 3-D position error sqrt(trace(cov)) of pixel (u, v) mapped into T's parent frame."""
    cov = pixel_point_covariance(matrix, covariance, spacing, spacing_std, u, v)
    return np.sqrt(np.trace(cov, axis1=-2, axis2=-1))


def correlation(covariance) -> np.ndarray:
    C = np.asarray(covariance, dtype=float)
    sd = np.sqrt(np.clip(np.diag(C), 0.0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        r = C / np.outer(sd, sd)
    return np.where(np.isfinite(r), r, 0.0)


def probe_calibrations(doc: dict) -> list[tuple[str, str]]:
    """(transform name, pixel_spacing name) for each transform whose child is a spacing's frame."""
    out = []
    for sname, s in (doc.get("pixel_spacing") or {}).items():
        for tname, t in (doc.get("transforms") or {}).items():
            if s.get("frame") is not None and t.get("child") == s.get("frame"):
                out.append((tname, sname))
    return out


def image_size_of(spacing_entry: dict) -> tuple[tuple[int, int], bool]:
    """((width, height), given) -- the result's image_size, else DEFAULT_IMAGE_SIZE."""
    size = spacing_entry.get("image_size")
    if size is not None and len(size) == 2:
        return (int(size[0]), int(size[1])), True
    return DEFAULT_IMAGE_SIZE, False


# ---------------------------------------------------------------------------------------------
# formatting
# ---------------------------------------------------------------------------------------------

def fmt_std(x: float) -> str:
    return f"{float(x):.3g}"


def fmt_est(x: float, std: float | None = None) -> str:
    """The estimate to one digit below the sigma's second significant digit."""
    x = float(x)
    if std is None or not np.isfinite(std) or std <= 0:
        return f"{x:.6g}"
    dec = max(0, min(12, 2 - int(math.floor(math.log10(std)))))
    return f"{x:.{dec}f}"


def _esc(s) -> str:
    return html.escape(str(s))


def _slug(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", s)


# ---------------------------------------------------------------------------------------------
# the table of unknowns
# ---------------------------------------------------------------------------------------------

def unknown_rows(doc: dict) -> list[dict]:
    """One row per estimated scalar: unknown, param, estimate, std, unit, lo, hi, note."""
    unit = doc.get("length_unit", "mm")
    rows: list[dict] = []

    def add(unknown, param, est, std, u, note="", lohi=True):
        std = float(std)
        row = {"unknown": unknown, "param": param, "estimate": None if est is None else float(est),
               "std": std, "unit": u, "note": note}
        if est is None:
            row["lo"], row["hi"] = -Z95 * std, Z95 * std
        else:
            row["lo"], row["hi"] = float(est) - Z95 * std, float(est) + Z95 * std
        rows.append(row)

    for name, t in (doc.get("transforms") or {}).items():
        for k, ax in enumerate("xyz"):
            add(name, f"t{ax}", t["translation"][k], t["std_translation"][k], unit,
                "parent axes")
        for k, ax in enumerate("xyz"):
            add(name, f"r{ax}", None, t["std_rotation_deg"][k], "deg",
                f"rotation error about the child's {ax} axis")
    for name, s in (doc.get("pixel_spacing") or {}).items():
        for k, ax in enumerate("uv"):
            add(f"pixel_spacing/{name}", f"s_{ax}", s["value"][k], s["std"][k], f"{unit}/px")
    for name, e in (doc.get("intrinsics") or {}).items():
        for p in ("fx", "fy", "cx", "cy"):
            add(f"intrinsics/{name}", p, e[p], e["std"][p], "px")
        dist_names = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
        for k, (val, sd) in enumerate(zip(e.get("dist") or [], (e["std"].get("dist") or []))):
            add(f"intrinsics/{name}", dist_names[k] if k < len(dist_names) else f"d{k}", val, sd,
                "")
    for name, p in (doc.get("points") or {}).items():
        for k, ax in enumerate("xyz"):
            add(f"points/{name}", ax, p["value"][k], p["std"][k], unit)
    for name, e in (doc.get("time_offsets") or {}).items():
        add(f"time_offsets/{name}", "dt", e["value"], e["std"], "s")
    return rows


def _rotation_text(t: dict) -> str:
    w, x, y, z = (float(a) for a in t["quaternion_wxyz"])
    n = math.sqrt(x * x + y * y + z * z)
    ang = math.degrees(2 * math.atan2(n, abs(w)))
    axis = [a / n * (1 if w >= 0 else -1) for a in (x, y, z)] if n > 0 else [0.0, 0.0, 1.0]
    return f"{ang:.4f} deg about [{axis[0]:.4f}, {axis[1]:.4f}, {axis[2]:.4f}]"


# ---------------------------------------------------------------------------------------------
# figures
# ---------------------------------------------------------------------------------------------

def _plt():
    import matplotlib
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    return plt


def _png(fig) -> bytes:
    """The figure as PNG bytes, cropped to its content as ``bbox_inches="tight"`` crops it
    (its tight box, padded 0.1 in). The box comes from the canvas's renderer: savefig's own
    tight option finds it by drawing and encoding the whole figure once more (the same bytes,
    18 % faster: tests/test_report_html.py)."""
    plt = _plt()
    buf = io.BytesIO()
    bbox = fig.get_tightbbox(fig.canvas.get_renderer()).padded(0.1)
    fig.savefig(buf, format="png", dpi=100, bbox_inches=bbox)
    plt.close(fig)
    return buf.getvalue()


def fig_correlation(name: str, covariance) -> bytes:
    plt = _plt()
    r = correlation(covariance)
    fig, ax = plt.subplots(figsize=(4.2, 3.6))
    im = ax.imshow(r, cmap="RdBu_r", vmin=-1, vmax=1)
    ax.set_xticks(range(6), PARAM_LABELS)
    ax.set_yticks(range(6), PARAM_LABELS)
    for i in range(6):
        for j in range(6):
            ax.text(j, i, f"{r[i, j]:.2f}", ha="center", va="center", fontsize=7,
                    color="white" if abs(r[i, j]) > 0.6 else "black")
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    ax.set_title(f"{name}: correlation", fontsize=9)
    return _png(fig)


def pixel_error_grid(t: dict, s: dict, size, n=(64, 48)):
    w, h = size
    u = np.linspace(0, w, n[0])
    v = np.linspace(0, h, n[1])
    U, V = np.meshgrid(u, v)
    sig = pixel_error_sigma(t["matrix"], t["covariance"], s["value"], s["std"], U, V)
    return u, v, sig


def annotated_points(size) -> dict:
    w, h = size
    return {"top-left (0, 0)": (0.0, 0.0), f"top-right ({w}, 0)": (float(w), 0.0),
            f"bottom-left (0, {h})": (0.0, float(h)),
            f"bottom-right ({w}, {h})": (float(w), float(h)),
            f"centre ({w / 2:g}, {h / 2:g})": (w / 2, h / 2)}


def fig_pixel_error(tname: str, t: dict, s: dict, size, given: bool, unit: str) -> bytes:
    plt = _plt()
    u, v, sig = pixel_error_grid(t, s, size)
    w, h = size
    fig, ax = plt.subplots(figsize=(6.4, min(9.0, max(2.5, 6.4 * h / max(w, 1) + 0.6))))
    im = ax.imshow(sig, extent=(0, w, h, 0), origin="upper", cmap="viridis", aspect="equal")
    cs = ax.contour(u, v, sig, colors="white", linewidths=0.6)
    ax.clabel(cs, fontsize=7, fmt="%.3g")
    for label, (pu, pv) in annotated_points(size).items():
        val = float(pixel_error_sigma(t["matrix"], t["covariance"], s["value"], s["std"], pu, pv))
        ax.plot(pu, pv, "o", color="red", ms=4, clip_on=False)
        ha = "left" if pu < w / 2 else ("right" if pu > w / 2 else "center")
        va = "top" if pv < h / 2 else ("bottom" if pv > h / 2 else "bottom")
        ax.annotate(f"{val:.3g} {unit}", (pu, pv), fontsize=8, color="red", ha=ha, va=va,
                    xytext=(4 if ha == "left" else -4 if ha == "right" else 0,
                            -4 if va == "top" else 4), textcoords="offset points",
                    bbox={"boxstyle": "round,pad=0.15", "fc": "white", "alpha": 0.8, "lw": 0})
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    src = "image_size from the result" if given else "image_size not in the result: 640x480 assumed"
    ax.set_title(f"{tname}: 1-sigma error of a pixel in '{t.get('parent')}' ({unit})\n"
                 f"{w}x{h} px, {src}", fontsize=9)
    fig.colorbar(im, ax=ax, label=f"sqrt(trace cov) ({unit})", fraction=0.046, pad=0.04)
    return _png(fig)


def fig_whitened(residuals: dict) -> bytes:
    plt = _plt()
    names = list(residuals)
    vals = [float(residuals[n].get("rms_whitened", float("nan"))) for n in names]
    fig, ax = plt.subplots(figsize=(max(4.0, 0.9 * len(names) + 2), 3.0))
    colors = ["tab:red" if (np.isfinite(x) and x > 1.5) else "tab:blue" for x in vals]
    ax.bar(range(len(names)), vals, color=colors)
    ax.axhline(1.0, color="k", ls="--", lw=0.8, label="expected 1")
    ax.set_xticks(range(len(names)), names, rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("whitened RMS")
    ax.set_title("whitened RMS per observation", fontsize=9)
    ax.legend(fontsize=7)
    return _png(fig)


def fig_outliers(outliers: list) -> bytes:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.2))
    by: dict = {}
    for o in outliers:
        by.setdefault(o.get("observation", "?"), []).append((float(o.get("t", np.nan)),
                                                             float(o.get("z", np.nan))))
    for name, pts in by.items():
        a = np.array(pts)
        ax.plot(a[:, 0], a[:, 1], ".", ms=4, label=f"{name} ({len(pts)})")
    zs = np.array([float(o.get("z", np.nan)) for o in outliers])
    zs = zs[np.isfinite(zs)]
    if zs.size and np.all(zs > 0) and zs.max() / zs.min() > 30:
        ax.set_yscale("log")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("z (whitened residual)")
    ax.set_title("outliers: z over time", fontsize=9)
    ax.legend(fontsize=7)
    return _png(fig)


#: Whitened residuals beyond this are counted, not drawn, in the histograms.
HIST_RANGE = 5.0


def fig_whitened_histogram(label: str, kind: str, whitened, outlier) -> bytes:
    """Histogram of every whitened residual component r_k / std_k of one observation (inlier
    rows; outlier rows counted in the legend) with the N(0, 1) density a correct noise model
    gives."""
    from .distributions import normal_pdf

    plt = _plt()
    comp = np.asarray(whitened, dtype=float)
    keep = ~np.asarray(outlier, dtype=bool)
    x = comp[keep].ravel()
    x = x[np.isfinite(x)]
    inside = x[np.abs(x) <= HIST_RANGE]
    fig, ax = plt.subplots(figsize=(4.6, 3.2))
    bins = np.linspace(-HIST_RANGE, HIST_RANGE, 51)
    ax.hist(inside, bins=bins, density=False, weights=np.full(inside.size, 1.0 / max(x.size, 1)
                                                              / (bins[1] - bins[0])),
            color="tab:blue", alpha=0.7, label=f"{x.size} components")
    g = np.linspace(-HIST_RANGE, HIST_RANGE, 400)
    ax.plot(g, normal_pdf(g), "k-", lw=1.2, label="N(0, 1)")
    extra = [f"sd {np.std(x):.3f}" if x.size else "no rows"]
    if x.size - inside.size:
        extra.append(f"{x.size - inside.size} beyond +-{HIST_RANGE:g}")
    if int(np.sum(~keep)):
        extra.append(f"{int(np.sum(~keep))} outlier rows left out")
    ax.plot([], [], " ", label=", ".join(extra))
    ax.set_xlabel("whitened residual r / sigma")
    ax.set_ylabel("density")
    ax.set_title(f"{label} ({kind}): whitened residuals", fontsize=9)
    _legend_beside(ax)
    return _png(fig)


def _legend_beside(ax) -> None:
    """The legend right of the axes, where it hides no bar (bbox_inches='tight' makes room)."""
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)


def sample_rms(t, z, dim: int, keep=None):
    """Per distinct time of the kept rows: (t, whitened RMS sqrt(mean z^2 / dim) over them)."""
    t = np.asarray(t, dtype=float)
    z = np.asarray(z, dtype=float)
    if keep is not None:
        t, z = t[np.asarray(keep, dtype=bool)], z[np.asarray(keep, dtype=bool)]
    ut, inv = np.unique(t, return_inverse=True)
    inv = np.asarray(inv).reshape(-1)
    ss = np.bincount(inv, weights=z ** 2, minlength=len(ut))
    n = np.bincount(inv, minlength=len(ut))
    return ut, np.sqrt(ss / np.maximum(n, 1) / max(dim, 1))


#: Observations made of views (camera images), whose ``t`` is often a view's number (detect
#: writes view k at t = k s): plotted against the view, in time order.
VIEW_KINDS = ("corner",)


def fig_residual_time(label: str, kind: str, t, z, dim: int, outlier) -> bytes:
    """Whitened RMS of each sample (the inlier rows at one time) against its timestamp (for
    the views of a camera, against the view's number in time order), and every outlier row
    (its whitened norm / sqrt(dim)) as a red cross at its time."""
    plt = _plt()
    out = np.asarray(outlier, dtype=bool)
    t = np.asarray(t, dtype=float)
    views = kind in VIEW_KINDS
    if views:  # the view's number among the distinct times, from 0
        t = np.unique(t, return_inverse=True)[1].reshape(-1).astype(float)
    ut, rms = sample_rms(t, z, dim, ~out)
    fig, ax = plt.subplots(figsize=(6.4, 3.0))
    ax.plot(ut, rms, ".-", color="tab:blue", ms=3, lw=0.5,
            label=f"{len(ut)} {'views' if views else 'samples'} (inliers)")
    zo = np.asarray(z, dtype=float)[out] / np.sqrt(max(dim, 1))
    if out.any():
        ax.plot(np.asarray(t, dtype=float)[out], zo, "x", color="tab:red", ms=5,
                label=f"outlier rows ({int(out.sum())})")
    ax.axhline(1.0, color="k", ls="--", lw=0.8, label="expected 1")
    both = np.concatenate([rms, zo])
    if both.size and np.nanmax(both) > 30 * max(np.nanmin(both[both > 0]) if (both > 0).any()
                                                 else 1.0, 1e-12):
        ax.set_yscale("log")
    ax.set_xlabel("view (in time order, from 0)" if views else "t (s)")
    ax.set_ylabel("whitened RMS")
    ax.set_title(f"{label} ({kind}): per {'view' if views else 'sample over time'}", fontsize=9)
    ax.legend(fontsize=7)
    return _png(fig)


def fig_metric(name: str, unit: str, value: float, per_sample) -> bytes:
    """Histogram of a validation metric's per-sample values, its value marked."""
    plt = _plt()
    x = np.asarray(per_sample, dtype=float)
    x = x[np.isfinite(x)]
    fig, ax = plt.subplots(figsize=(4.6, 3.0))
    if x.size:
        hi = np.quantile(x, 0.99) if x.size > 20 else x.max()
        ax.hist(np.clip(x, None, hi), bins=min(40, max(5, x.size // 5)), color="tab:green",
                alpha=0.75, label=f"{x.size} samples")
    ax.axvline(float(value), color="k", ls="--", lw=1.0, label=f"value {float(value):.4g}")
    ax.set_xlabel(f"{name} ({unit})" if unit else name)
    ax.set_ylabel("count")
    ax.set_title(held_out_title(name), fontsize=9)
    _legend_beside(ax)
    return _png(fig)


def held_out_title(name: str) -> str:
    """A validation metric's title: ``held-out <name>``, unless the name says it already."""
    return name if name.startswith("held-out") else f"held-out: {name}"


def validation_tables(validation: dict, lazy: bool = False
                      ) -> tuple[list[str], list[str], list[tuple[str, str, object]]]:
    """HTML lines, Markdown lines and figures (file name, caption, png) of a validation dict
    ``{"metrics": {name: {"value": float, "unit": str, "per_sample": [float] (optional)}},
    "dataset": str (optional), "source": str (optional), ...}``: one table of every metric
    and a histogram of each metric that has per-sample values. ``lazy``: each figure's
    ``draw() -> png`` in place of its bytes (write_report draws them side by side)."""
    metrics = validation.get("metrics") or {}
    h = [f"<p>Held-out dataset: <code>{_esc(validation.get('dataset', '?'))}</code>"
         f" <span class='muted'>({_esc(validation.get('source', ''))})</span></p>"]
    m = [f"Held-out dataset: `{validation.get('dataset', '?')}` ({validation.get('source', '')})\n"]
    if validation.get("refitted"):
        note = ("fitted on the held-out data (not in the result): "
                + ", ".join(validation["refitted"]))
        h.append(f"<p class='muted'>{_esc(note)}</p>")
        m.append(note + "\n")
    h.append("<table id='validation'><tr><th class='l'>metric</th><th>value</th>"
             "<th class='l'>unit</th><th>samples</th><th>median</th><th>95 %</th></tr>")
    m.append("| metric | value | unit | samples | median | 95 % |\n|---|---|---|---|---|---|")
    figs = []
    for name, e in metrics.items():
        per = np.asarray(e.get("per_sample") or [], dtype=float)
        med = f"{np.median(per):.4g}" if per.size else "-"
        p95 = f"{np.quantile(per, 0.95):.4g}" if per.size else "-"
        val = float(e.get("value", np.nan))
        cells = [name, f"{val:.4g}", e.get("unit", ""), per.size or "-", med, p95]
        h.append(f"<tr data-metric='{_esc(name)}'><td class='l'>{_esc(name)}</td>"
                 f"<td data-value='{val!r}'>{_esc(cells[1])}</td><td class='l'>"
                 f"{_esc(cells[2])}</td>" + "".join(f"<td>{_esc(c)}</td>" for c in cells[3:])
                 + "</tr>")
        m.append("| " + " | ".join(str(c) for c in cells) + " |")
        if per.size:
            draw = functools.partial(fig_metric, name, e.get("unit", ""), val, per)
            figs.append((f"report_validation_{_slug(name)}.png", held_out_title(name),
                         draw if lazy else draw()))
    h.append("</table>")
    m.append("")
    return h, m, figs


# ---------------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------------

def _sample_of(per_row: dict, outlier: dict) -> tuple[str, str]:
    """(sample, item) of an outlier row, looked up in residuals.csv by observation, t and line;
    '-' when the file is not there."""
    e = per_row.get(outlier.get("observation"))
    if e is None:
        return "-", "-"
    hit = np.flatnonzero((np.abs(e["t"] - float(outlier.get("t", np.nan))) < 1e-6)
                         & (e["line"] == int(outlier.get("line", 0))))
    if not hit.size:
        return "-", "-"
    k = int(hit[0])
    return str(int(e["sample"][k])), str(int(e["item"][k]))


_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:12px 18px;
color:#222;font-size:14px}
h1{font-size:20px;margin:4px 0 8px}
h2{font-size:16px;margin:18px 0 6px;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:4px 0} td,th{border:1px solid #ccc;padding:2px 6px;
text-align:right;font-variant-numeric:tabular-nums} th{background:#f1f1f1}
td.l,th.l{text-align:left}
#probe-summary{background:#eef6ff;border:2px solid #3b7dd8;padding:6px 10px;margin:6px 0;
display:inline-block}
#probe-summary td.big{font-size:16px;font-weight:bold}
#warnings{background:#fff3cd;border:2px solid #d39e00;padding:6px 10px;margin:6px 0;
max-height:140px;overflow:auto}
#warnings.none{background:#e9f7ef;border-color:#2e8b57}
.scroll{max-height:320px;overflow:auto;display:inline-block}
.fig{display:inline-block;margin:4px;vertical-align:top} .muted{color:#666;font-size:12px}
"""


@dataclass
class _FigureSlot:
    """Where figure ``index`` goes in the report's HTML lines, until it is drawn."""
    index: int


def write_report(result_dir, validation: dict | None = None, *,
                 name: str | None = None) -> tuple[Path, Path]:
    """Write ``report.html`` and ``report.md`` of ``result_dir/result.yaml``; return the paths.
    ``name``: the result's name in the title (default the folder's: a command that writes into
    a temporary folder first gives the final one's).

    Read too when present beside it: ``residuals.csv`` and ``consistency.yaml`` (written by
    :func:`factorcal.report.write_diagnostics`: histograms of the whitened residuals, the
    per-sample plot over time, the chi^2 table, the outliers' sample numbers) and
    ``validation.yaml`` (held-out validation, used when ``validation`` is not given; its
    format is :func:`validation_tables`')."""
    from .report import CONSISTENCY_FILE, RESIDUALS_FILE, VALIDATION_FILE, read_residual_rows

    result_dir = Path(result_dir)
    doc = yaml.safe_load((result_dir / "result.yaml").read_text())
    if not isinstance(doc, dict):
        raise ValueError(f"{result_dir / 'result.yaml'}: not a factorcal result")
    unit = doc.get("length_unit", "mm")
    transforms = doc.get("transforms") or {}
    spacings = doc.get("pixel_spacing") or {}
    residuals = doc.get("residuals") or {}
    outliers = doc.get("outliers") or []
    warnings = doc.get("warnings") or []
    fit = doc.get("fit") or {}
    rows = unknown_rows(doc)
    per_row = (read_residual_rows(result_dir / RESIDUALS_FILE)
               if (result_dir / RESIDUALS_FILE).is_file() else {})
    chi2_groups = (yaml.safe_load((result_dir / CONSISTENCY_FILE).read_text()) or {}
                   if (result_dir / CONSISTENCY_FILE).is_file() else {})
    if validation is None and (result_dir / VALIDATION_FILE).is_file():
        validation = yaml.safe_load((result_dir / VALIDATION_FILE).read_text())

    figures: list[tuple[str, str, object]] = []  # (file name, caption, draw() -> png)

    h: list[str] = []
    m: list[str] = []
    title = f"factorcal report: {name or result_dir.resolve().name}"
    h.append(f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{_esc(title)}</title>"
             f"<style>{_CSS}</style></head><body>")
    h.append(f"<h1>{_esc(title)}</h1>")
    m.append(f"# {title}\n")
    fmt_line = (f"format {doc.get('format', '?')}, length unit {unit}; "
                f"1 sigma and 95 % bounds (+-{Z95} sigma)")

    # --- probe calibration summary (top) ---------------------------------------------------
    probes = probe_calibrations(doc)
    probe_info = []
    for tname, sname in probes:
        t, s = transforms[tname], spacings[sname]
        size, given = image_size_of(s)
        pts = {k: float(pixel_error_sigma(t["matrix"], t["covariance"], s["value"], s["std"],
                                          pu, pv))
               for k, (pu, pv) in annotated_points(size).items()}
        _, _, grid = pixel_error_grid(t, s, size)
        probe_info.append((tname, sname, size, given, pts, float(np.max(grid))))
    if probe_info:
        h.append("<div id='probe-summary'><b>Ultrasound probe calibration</b>"
                 "<table><tr><th class='l'>transform</th><th>1&sigma; translation "
                 f"x, y, z ({_esc(unit)}, parent axes)</th><th>1&sigma; rotation x, y, z "
                 "(deg, child axes)</th><th>pixel error 1&sigma; centre / max "
                 f"({_esc(unit)})</th></tr>")
        m.append("## Ultrasound probe calibration\n")
        m.append(f"| transform | 1 sigma translation x, y, z ({unit}, parent axes) | "
                 f"1 sigma rotation x, y, z (deg, child axes) | pixel error 1 sigma centre / max "
                 f"({unit}) |\n|---|---|---|---|")
        for tname, sname, size, given, pts, mx in probe_info:
            t = transforms[tname]
            st = t["std_translation"]
            sr = t["std_rotation_deg"]
            centre = [v for k, v in pts.items() if k.startswith("centre")][0]
            cells_t = " ".join(f"<span class='probe-std-t' data-value='{float(x)!r}'>"
                               f"{fmt_std(x)}</span>" for x in st)
            cells_r = " ".join(f"<span class='probe-std-r' data-value='{float(x)!r}'>"
                               f"{fmt_std(x)}</span>" for x in sr)
            h.append(f"<tr data-transform='{_esc(tname)}'><td class='l'>{_esc(tname)} "
                     f"<span class='muted'>({_esc(t.get('parent'))} &larr; "
                     f"{_esc(t.get('child'))})</span></td>"
                     f"<td class='big'>{cells_t}</td><td class='big'>{cells_r}</td>"
                     f"<td class='big'>{centre:.3g} / {mx:.3g}</td></tr>")
            m.append(f"| {tname} | {', '.join(fmt_std(x) for x in st)} | "
                     f"{', '.join(fmt_std(x) for x in sr)} | {centre:.3g} / {mx:.3g} |")
        h.append("</table></div>")
        m.append("")

    # --- warnings (prominent) ---------------------------------------------------------------
    if warnings:
        h.append(f"<div id='warnings'><b>&#9888; {len(warnings)} warning(s)</b><ul>")
        h.extend(f"<li>{_esc(w)}</li>" for w in warnings)
        h.append("</ul></div>")
        m.append(f"## Warnings ({len(warnings)})\n")
        m.extend(f"> **WARNING:** {w}\n>" for w in warnings)
        m.append("")
    else:
        h.append("<div id='warnings' class='none'>No warnings.</div>")
        m.append("**No warnings.**\n")

    chi2, dof = fit.get("chi2"), fit.get("dof")
    fit_text = ""
    if chi2 is not None and dof:
        # dof is the fit's redundancy (a real number once rejected rows and weights count)
        fit_text = (f"chi2 = {float(chi2):.6g}, dof = {float(dof):.1f}, chi2/dof = "
                    f"{float(chi2) / float(dof):.4f} (the fit's variance factor, 1 when the "
                    f"noise levels agree with the data), robust kernel "
                    f"{fit.get('robust_kernel', '?')}")
        if "iterations" in fit:
            fit_text += f", {fit['iterations']} iterations"
    h.append(f"<div id='fit'><b>Fit:</b> <span id='chi2dof'>{_esc(fit_text)}</span> "
             f"<span class='muted'>{_esc(fmt_line)}</span></div>")
    m.append(f"**Fit:** {fit_text}  \n{fmt_line}\n")
    if doc.get("target"):  # calibrate --target (factorcal.active.verdict)
        from .report import summary_lines_of_target

        line = summary_lines_of_target(doc["target"])
        h.append(f"<div id='target'><b>Target:</b> {_esc(line)}</div>")
        m.append(f"**Target:** {line}\n")

    # --- table of unknowns ------------------------------------------------------------------
    h.append("<h2>Unknowns</h2><table id='unknowns'><tr><th class='l'>unknown</th>"
             "<th class='l'>parameter</th><th>estimate</th><th>&plusmn; 1&sigma;</th>"
             "<th class='l'>unit</th><th>95 % low</th><th>95 % high</th>"
             "<th class='l'>note</th></tr>")
    m.append("## Unknowns\n")
    m.append("| unknown | parameter | estimate | +- 1 sigma | unit | 95 % low | 95 % high | note |")
    m.append("|---|---|---|---|---|---|---|---|")
    last = None
    for r in rows:
        est = "0 (error)" if r["estimate"] is None else fmt_est(r["estimate"], r["std"])
        lo = fmt_est(r["lo"], r["std"])
        hi = fmt_est(r["hi"], r["std"])
        ev = "" if r["estimate"] is None else f" data-value='{r['estimate']!r}'"
        name_cell = _esc(r["unknown"]) if r["unknown"] != last else ""
        if r["unknown"] != last and r["unknown"] in transforms:
            rot = _esc(_rotation_text(transforms[r["unknown"]]))
            name_cell += f"<br><span class='muted'>rotation {rot}</span>"
        h.append(f"<tr data-unknown='{_esc(r['unknown'])}' data-param='{_esc(r['param'])}'>"
                 f"<td class='l'>{name_cell}</td><td class='l'>{_esc(r['param'])}</td>"
                 f"<td class='est'{ev}>{est}</td>"
                 f"<td class='std' data-value='{r['std']!r}'>{fmt_std(r['std'])}</td>"
                 f"<td class='l'>{_esc(r['unit'])}</td><td class='lo' data-value='{r['lo']!r}'>"
                 f"{lo}</td><td class='hi' data-value='{r['hi']!r}'>{hi}</td>"
                 f"<td class='l muted'>{_esc(r['note'])}</td></tr>")
        m.append(f"| {r['unknown'] if r['unknown'] != last else ''} | {r['param']} | {est} | "
                 f"{fmt_std(r['std'])} | {r['unit']} | {lo} | {hi} | {r['note']} |")
        last = r["unknown"]
    h.append("</table>")
    if transforms:
        h.append("<p class='muted'>Translations: 1&sigma; in the parent's axes "
                 "(std_translation). Rotations: 1&sigma; of the rotation error about the child "
                 "frame's own axes (std_rotation_deg); the 95 % bounds are &plusmn;1.96&sigma; "
                 "about the estimate.</p>")
        m.append("\nTranslations: 1 sigma in the parent's axes. Rotations: 1 sigma of the rotation "
                 "error about the child frame's axes; 95 % bounds are +-1.96 sigma.\n")
        m.append("| transform | rotation (axis-angle) |\n|---|---|")
        m.extend(f"| {n} | {_rotation_text(t)} |" for n, t in transforms.items())
        m.append("")

    def add_fig(fname: str, caption: str, draw):
        """A figure at this place of the report: ``draw()`` gives its PNG, called once every
        figure is known (they are drawn side by side: factorcal.parallel.map_forked)."""
        figures.append((fname, caption, draw))
        h.append(_FigureSlot(len(figures) - 1))
        m.append(f"![{caption}]({fname})\n")

    # --- pixel error maps -------------------------------------------------------------------
    if probe_info:
        h.append("<h2>Predicted pixel error of the probe calibration</h2>")
        m.append("## Predicted pixel error of the probe calibration\n")
        note = ("First-order propagation of the pose covariance (dp/d&delta; = [-R [q]x, R], "
                "q = [s_u u, s_v v, 0]) plus the pixel spacing std, taken independent of the "
                "pose; the value is sqrt(trace) of the 3-D covariance of the mapped point.")
        h.append(f"<p class='muted'>{note}</p>")
        m.append(note.replace("&delta;", "delta") + "\n")
        for tname, sname, size, given, pts, mx in probe_info:
            t, s = transforms[tname], spacings[sname]
            src = ("image_size from the result" if given
                   else "image_size not in the result: 640x480 px assumed")
            h.append(f"<p>{_esc(tname)} with pixel_spacing/{_esc(sname)}: {size[0]}x{size[1]} "
                     f"px ({_esc(src)}).</p><table class='pixel-error' "
                     f"data-transform='{_esc(tname)}'><tr><th class='l'>pixel</th>"
                     f"<th>1&sigma; ({_esc(unit)})</th></tr>")
            m.append(f"{tname} with pixel_spacing/{sname}: {size[0]}x{size[1]} px ({src}).\n")
            m.append(f"| pixel | 1 sigma ({unit}) |\n|---|---|")
            for k, val in pts.items():
                h.append(f"<tr><td class='l'>{_esc(k)}</td><td data-value='{val!r}'>"
                         f"{val:.4g}</td></tr>")
                m.append(f"| {k} | {val:.4g} |")
            h.append("</table>")
            m.append("")
            add_fig(f"report_pixel_error_{_slug(tname)}.png",
                    f"{tname}: 1-sigma pixel error map",
                    functools.partial(fig_pixel_error, tname, t, s, size, given, unit))

    # --- correlations -----------------------------------------------------------------------
    if transforms:
        h.append("<h2>Correlation of each transform's parameters</h2>")
        m.append("## Correlation of each transform's parameters\n")
        for name, t in transforms.items():
            if "covariance" in t:
                add_fig(f"report_corr_{_slug(name)}.png",
                        f"{name}: correlation (rx ry rz tx ty tz)",
                        functools.partial(fig_correlation, name, t["covariance"]))

    # --- residuals --------------------------------------------------------------------------
    h.append("<h2>Residuals</h2>")
    m.append("## Residuals\n")
    h.append(f"<p>{_esc(fit_text)}</p>")
    h.append("<table id='residuals'><tr><th class='l'>observation</th><th class='l'>kind</th>"
             "<th class='l'>source</th><th>count</th><th>rms</th><th class='l'>unit</th>"
             "<th>whitened rms</th><th>down-weighted</th><th>outliers</th></tr>")
    m.append("| observation | kind | source | count | rms | unit | whitened rms | down-weighted | "
             "outliers |\n|---|---|---|---|---|---|---|---|---|")
    for name, e in residuals.items():
        rms = f"{float(e['rms']):.4g}" if "rms" in e else "-"
        if "rms_rotation_deg" in e:
            rms += f" / {float(e['rms_rotation_deg']):.4g} deg"
        wr = f"{float(e['rms_whitened']):.4g}" if "rms_whitened" in e else "-"
        cells = [name, e.get("kind", ""), e.get("source", ""), e.get("count", ""), rms,
                 e.get("unit", ""), wr, e.get("downweighted", ""), e.get("outliers", "")]
        h.append(f"<tr data-observation='{_esc(name)}'>" + "".join(
            f"<td{' class=l' if i in (0, 1, 2, 5) else ''}>{_esc(c)}</td>"
            for i, c in enumerate(cells)) + "</tr>")
        m.append("| " + " | ".join(str(c) for c in cells) + " |")
    h.append("</table>")
    m.append("")
    if residuals:
        add_fig("report_whitened_rms.png", "whitened RMS per observation (1 expected)",
                functools.partial(fig_whitened, residuals))

    # --- chi^2 consistency per noise level ------------------------------------------------------
    if chi2_groups:
        h.append("<h3>&chi;&sup2; consistency per noise level</h3>"
                 "<table id='consistency'><tr><th class='l'>noise level</th><th>&chi;&sup2;"
                 "</th><th>dof</th><th>&chi;&sup2;/dof</th><th>band of a correct model</th>"
                 "<th>p-value</th><th class='l'>verdict</th></tr>")
        m.append("### chi2 consistency per noise level\n")
        m.append("| noise level | chi2 | dof | chi2/dof | band | p-value | verdict |\n"
                 "|---|---|---|---|---|---|---|")
        for name, c in chi2_groups.items():
            q = c.get("chi2_per_dof")
            band = (f"{c['band'][0]:.3f}-{c['band'][1]:.3f} ({100 * c['probability']:g} %)"
                    if "band" in c else "-")
            cells = [name, f"{c['chi2']:.5g}", f"{c['dof']:.5g}",
                     "-" if q is None else f"{q:.4f}", band,
                     f"{c['p_value']:.3g}" if "p_value" in c else "-", c.get("verdict", "")]
            h.append(f"<tr data-observation='{_esc(name)}' data-chi2dof='{q!r}'>" + "".join(
                f"<td{' class=l' if i in (0, 6) else ''}>{_esc(x)}</td>"
                for i, x in enumerate(cells)) + "</tr>")
            m.append("| " + " | ".join(cells) + " |")
        h.append("</table><p class='muted'>Each noise level's share of the fit's &chi;&sup2; "
                 "and its redundancy (dof: the residuals it explains less the share the "
                 "unknowns absorb; rejected rows count in neither), so &chi;&sup2;/dof is its "
                 "variance factor, 1 when the level agrees with the data. The same figures "
                 "make the summary's chi2/dof and the warnings.</p>")
        m.append("")

    # --- whitened residual histograms and per-sample plots -------------------------------------
    if per_row:
        h.append("<h3>Whitened residuals: histograms and over time</h3>")
        m.append("### Whitened residuals: histograms and over time\n")
        for name, e in per_row.items():
            add_fig(f"report_hist_{_slug(name)}.png",
                    f"{name}: whitened residuals against N(0, 1)",
                    functools.partial(fig_whitened_histogram, name, e["kind"], e["whitened"],
                                      e["outlier"]))
            add_fig(f"report_time_{_slug(name)}.png",
                    f"{name}: whitened RMS per "
                    f"{'view' if e['kind'] in VIEW_KINDS else 'sample over time'} "
                    "(outliers in red)",
                    functools.partial(fig_residual_time, name, e["kind"], e["t"], e["z"],
                                      e["whitened"].shape[1], e["outlier"]))
    elif residuals:
        h.append(f"<p class='muted'>No {RESIDUALS_FILE} beside result.yaml: no per-row "
                 "histograms (factorcal calibrate writes it).</p>")

    # --- outliers ---------------------------------------------------------------------------
    h.append(f"<h2>Outliers ({len(outliers)})</h2>")
    m.append(f"## Outliers ({len(outliers)})\n")
    if outliers:
        add_fig("report_outliers.png", "outlier z over time",
                functools.partial(fig_outliers, outliers))
        h.append("<div class='scroll'><table id='outliers'><tr><th class='l'>observation</th>"
                 "<th class='l'>file</th><th>line</th><th>t (s)</th><th>sample</th>"
                 "<th>item</th><th>z</th><th>weight</th></tr>")
        m.append("| observation | file | line | t (s) | sample | item | z | weight |\n"
                 "|---|---|---|---|---|---|---|---|")
        for o in outliers:
            sample, item = _sample_of(per_row, o)
            cells = [o.get("observation", ""), o.get("file", ""), o.get("line", "-"),
                     f"{float(o.get('t', np.nan)):.6g}", sample, item,
                     f"{float(o.get('z', np.nan)):.4g}",
                     f"{float(o.get('weight', np.nan)):.3g}"]
            h.append("<tr>" + "".join(f"<td{' class=l' if i < 2 else ''}>{_esc(c)}</td>"
                                      for i, c in enumerate(cells)) + "</tr>")
            m.append("| " + " | ".join(str(c) for c in cells) + " |")
        h.append("</table></div>")
        m.append("")
    else:
        h.append("<p>None.</p>")
        m.append("None.\n")

    # --- held-out validation ---------------------------------------------------------------
    if validation:
        h.append("<h2 id='validation-section'>Held-out validation</h2>")
        m.append("## Held-out validation\n")
        vh, vm, vfigs = validation_tables(validation, lazy=True)
        h.extend(vh)
        m.extend(vm)
        for fname, caption, draw in vfigs:
            add_fig(fname, caption, draw)

    h.append("</body></html>")

    pngs = map_forked(lambda draw: draw(), [draw for _, _, draw in figures])
    for k, line in enumerate(h):
        if isinstance(line, _FigureSlot):
            _, caption, _ = figures[line.index]
            b64 = base64.b64encode(pngs[line.index]).decode("ascii")
            h[k] = (f"<div class='fig'><img alt='{_esc(caption)}' "
                    f"src='data:image/png;base64,{b64}'><br><span class='muted'>"
                    f"{_esc(caption)}</span></div>")
    for (fname, _, _), png in zip(figures, pngs):
        write_atomic(result_dir / fname, png)
    html_path = result_dir / "report.html"
    md_path = result_dir / "report.md"
    write_atomic(html_path, "\n".join(h).encode("utf-8"))
    write_atomic(md_path, ("\n".join(m) + "\n").encode("utf-8"))
    return html_path, md_path
