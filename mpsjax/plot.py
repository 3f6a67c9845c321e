"""PNG figures of a result.h5: particle snapshots, probe time series against experiment, solver diagnostics.

Uses matplotlib's object-oriented API with the Agg canvas only (no pyplot), so importing this module never
changes the backend of an interactive session and figures are freed as soon as they are saved.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.collections import EllipseCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from mpsjax.io import KIND_DUMMY, KIND_WALL, Result, read_result, read_snapshot
from mpsjax.metrics import load_martin_moyce, load_reference, nrmsd, surge_front_errors

__all__ = ["DPI", "NRMSD_WINDOW", "plot_result"]

DPI = 130
NRMSD_WINDOW = (3.0, 5.0)  # tau window of the NRMSD quoted in pressure-probe titles
N_DEFAULT_TIMES = 6
_CMAP = "viridis"


def _new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=DPI)
    return path


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def _pick_snapshots(snapshot_times: np.ndarray, times: Sequence[float] | None) -> list[int]:
    """Indices of the snapshots nearest to ``times`` (default: ~6 evenly spaced), unique, in time order."""
    if snapshot_times.size == 0:
        return []
    if times is None:
        k = min(N_DEFAULT_TIMES, snapshot_times.size)
        times = np.linspace(snapshot_times.min(), snapshot_times.max(), k)
    picked = {int(np.argmin(np.abs(snapshot_times - t))) for t in times}
    return sorted(picked, key=lambda i: (snapshot_times[i], i))


def _plot_particles(res: Result, out: Path, times: Sequence[float] | None) -> list[Path]:
    """One PNG per chosen snapshot, particles as touching dots coloured by pressure on a common scale."""
    idx = _pick_snapshots(res.snapshot_times, times)
    if not idx:
        return []
    snaps = [read_snapshot(res.path, res.snapshot_names[i]) for i in idx]
    spacing = float(res.attrs["particle_spacing"])
    g, height = float(res.attrs["g"]), float(res.attrs["reference_height"])

    coloured = [s["pressure"][s["kind"] != KIND_DUMMY] for s in snaps]
    pvals = np.concatenate(coloured) if coloured else np.zeros(1)
    pvals = pvals[np.isfinite(pvals)]
    lo, hi = np.percentile(pvals, [1.0, 99.0]) if pvals.size else (0.0, 1.0)
    if not hi > lo:
        hi = lo + max(1.0, abs(lo))
    norm = Normalize(vmin=float(lo), vmax=float(hi))

    allpos = np.concatenate([s["position"][:, :2] for s in snaps])
    allpos = allpos[np.all(np.isfinite(allpos), axis=1)]
    if allpos.size == 0:
        allpos = np.zeros((1, 2))
    xmin, ymin = allpos.min(axis=0) - spacing
    xmax, ymax = allpos.max(axis=0) + spacing
    xr, yr = max(xmax - xmin, spacing), max(ymax - ymin, spacing)
    ax_w = 8.0
    ax_h = float(np.clip(ax_w * yr / xr, 2.0, 7.0))
    px_per_particle = spacing / xr * ax_w * DPI
    edge = 0.4 if px_per_particle > 6 else 0.0

    written = []
    for snap in snaps:
        t = snap["time"]
        pos, p, kind = snap["position"][:, :2], snap["pressure"], snap["kind"]
        fig = _new_figure(ax_w + 1.6, ax_h + 0.8)
        ax = fig.add_subplot()
        dummy = kind == KIND_DUMMY
        wall = kind == KIND_WALL
        groups = [
            (dummy, dict(facecolors="0.7", edgecolors="0.5", linewidths=edge)),
            (wall, dict(cmap=_CMAP, norm=norm, edgecolors="0.15", linewidths=edge)),
            (~dummy & ~wall, dict(cmap=_CMAP, norm=norm, linewidths=0.0)),
        ]
        for mask, style in groups:
            if not mask.any():
                continue
            m = int(mask.sum())
            coll = EllipseCollection(
                np.full(m, spacing),
                np.full(m, spacing),
                np.zeros(m),
                units="xy",
                offsets=pos[mask],
                offset_transform=ax.transData,
                **style,
            )
            if "cmap" in style:
                coll.set_array(np.nan_to_num(p[mask], nan=float(lo)))
            ax.add_collection(coll)
        ax.set_xlim(xmin, xmax)
        ax.set_ylim(ymin, ymax)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        tau_val = t * np.sqrt(g / height)
        ax.set_title(
            rf"t = {t:.4f} s,   $\tau = t\sqrt{{g/H}}$ = {tau_val:.3f}   (wall: dark rim, dummy: grey)"
        )
        sm = ScalarMappable(norm=norm, cmap=_CMAP)
        fig.colorbar(sm, ax=ax, label="pressure [Pa]", extend="both", shrink=0.9)
        written.append(_save(fig, out / f"particles_t{t:.4f}.png"))
    return written


def _plot_pressure_probe(res: Result, name: str, meta: dict[str, Any], out: Path) -> Path:
    rho, g = float(res.attrs["rho"]), float(res.attrs["g"])
    height = float(res.attrs["reference_height"])
    t, p = res.probes[name]
    tau_num = t * np.sqrt(g / height)
    cp = p / (rho * g * height)
    fig = _new_figure(8.0, 4.5)
    ax = fig.add_subplot()
    title = f"{name}: pressure"
    if "position" in meta:
        title += " at (" + ", ".join(f"{v:.4g}" for v in np.ravel(meta["position"])) + ") m"
    ref = meta.get("reference")
    if ref:
        try:
            tau_exp, cp_exp = load_reference(str(ref))
        except (OSError, ValueError) as exc:
            title += f"\nreference {ref!r} unreadable: {exc}"
        else:
            keep = (tau_exp >= tau_num.min() - 0.1) & (tau_exp <= tau_num.max() + 0.1)
            ax.plot(
                tau_exp[keep],
                cp_exp[keep],
                color="k",
                lw=0.6,
                alpha=0.8,
                zorder=3,
                label=f"experiment ({ref})",
            )
            try:
                err = nrmsd(tau_num, cp, tau_exp, cp_exp, NRMSD_WINDOW)
            except ValueError:
                title += f"\nNRMSD: run does not cover tau in {list(NRMSD_WINDOW)}"
            else:
                w0, w1 = NRMSD_WINDOW
                ax.axvspan(w0, w1, color="tab:orange", alpha=0.08, lw=0)
                title += (
                    rf"     NRMSD over $\tau\in[{w0:g}, {w1:g}]$: {100 * err['range']:.1f}% of range, "
                    f"{100 * err['max']:.1f}% of max"
                )
    ax.plot(tau_num, cp, color="tab:blue", lw=1.0, label="mpsjax")
    ax.set_xlim(float(tau_num.min()), float(tau_num.max()))
    ax.set_xlabel(r"$\tau = t\sqrt{g/H}$")
    ax.set_ylabel(r"$C_p = p/(\rho g H)$")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=9)
    return _save(fig, out / f"probe_{_safe(name)}.png")


def _plot_surge_front(res: Result, name: str, meta: dict[str, Any], out: Path) -> Path:
    g = float(res.attrs["g"])
    t, z = res.probes[name]
    a = res.attrs.get("column_width", meta.get("column_width"))
    fig = _new_figure(7.0, 4.5)
    ax = fig.add_subplot()
    if a:
        a = float(a)
        T, Z = t * np.sqrt(2 * g / a), z / a
        markers = "osD^v<>"
        for k, (series, (T_exp, Z_exp)) in enumerate(load_martin_moyce().items()):
            label = f"Martin & Moyce 1952, {series}"
            try:
                err = surge_front_errors(T, Z, T_exp, Z_exp)
            except ValueError:
                pass
            else:
                label += f" (max err {100 * err['max']:.1f}%)"
            ax.plot(T_exp, Z_exp, ls="none", marker=markers[k % len(markers)], mfc="none", ms=5, label=label)
        ax.plot(T, Z, color="k", lw=1.2, label="mpsjax")
        ax.set_xlabel(r"$T = t\sqrt{2g/a}$")
        ax.set_ylabel(r"$Z = z/a$")
        ax.set_title(f"{name}: surge front (a = {a:.4g} m)", fontsize=10)
        if T.size:
            ax.set_xlim(0.0, max(float(T.max()) * 1.05, 1.0))
            ax.set_ylim(0.0, max(float(np.nanmax(Z)) * 1.1, 1.5) if np.isfinite(Z).any() else None)
    else:
        ax.plot(t, z, color="k", lw=1.2, label="mpsjax")
        ax.set_xlabel("t [s]")
        ax.set_ylabel(f"front position [{meta.get('units', 'm')}]")
        ax.set_title(f"{name}: surge front (no 'column_width' attribute: dimensional)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    return _save(fig, out / f"probe_{_safe(name)}.png")


def _plot_generic_probe(res: Result, name: str, meta: dict[str, Any], out: Path) -> Path:
    t, v = res.probes[name]
    kind = meta.get("kind", "probe")
    fig = _new_figure(7.0, 4.0)
    ax = fig.add_subplot()
    ax.plot(t, v, color="tab:blue", lw=1.0)
    ax.set_xlabel("t [s]")
    label = "height" if kind == "water_level" else "value"
    ax.set_ylabel(f"{label} [{meta.get('units', '-')}]")
    title = f"{name}: {kind}"
    if "position" in meta:
        title += " at (" + ", ".join(f"{x:.4g}" for x in np.ravel(meta["position"])) + ") m"
    elif "x" in meta:
        title += f" at x = {float(meta['x']):.4g} m"
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    return _save(fig, out / f"probe_{_safe(name)}.png")


def _plot_diagnostics(res: Result, out: Path) -> list[Path]:
    diag = res.diagnostics
    t = diag.get("time")
    if t is None or t.size == 0:
        return []
    names = ["ppe_iterations", "ppe_residual"] + sorted(
        k for k in diag if k not in ("time", "ppe_iterations", "ppe_residual")
    )[:6]
    fig = _new_figure(8.0, 1.9 * len(names) + 0.6)
    axes = fig.subplots(len(names), 1, sharex=True, squeeze=False)[:, 0]
    for ax, key in zip(axes, names, strict=True):
        y = diag.get(key, np.full(t.shape, np.nan)).astype(np.float64)
        if np.issubdtype(diag.get(key, np.zeros(0)).dtype, np.integer):
            y[y < 0] = np.nan  # -1 marks rows without a value
        ax.plot(t, y, lw=0.8, marker="." if t.size < 200 else None, ms=3)
        pos = y[np.isfinite(y)]
        if key == "ppe_residual" and pos.size and np.all(pos > 0):
            ax.set_yscale("log")
        ax.set_ylabel(key.replace("_", " "), fontsize=9)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    status = res.attrs.get("status", "")
    axes[0].set_title(f"solver diagnostics (status: {status})", fontsize=10)
    return [_save(fig, out / "diagnostics.png")]


def plot_result(
    path: str | Path, out_dir: str | Path | None = None, times: Sequence[float] | None = None
) -> list[Path]:
    """Write PNG figures for a result.h5 (or its run directory) and return their paths.

    particles_t<time>.png for the snapshots nearest ``times`` (default ~6 evenly spaced), probe_<NAME>.png
    per probe with samples (pressure as Cp against tau with its experimental reference; surge front as
    Z against T with Martin & Moyce; water level and others as value against t), and diagnostics.png.
    ``out_dir`` defaults to the folder of the h5 file.
    """
    res = read_result(path)
    assert res.path is not None
    out = Path(out_dir) if out_dir is not None else res.path.parent
    out.mkdir(parents=True, exist_ok=True)
    written = _plot_particles(res, out, times)
    for name, (t, _v) in res.probes.items():
        if t.size == 0:
            continue
        meta = res.probe_attrs.get(name, {})
        kind = meta.get("kind")
        if kind == "pressure":
            written.append(_plot_pressure_probe(res, name, meta, out))
        elif kind == "surge_front":
            written.append(_plot_surge_front(res, name, meta, out))
        else:
            written.append(_plot_generic_probe(res, name, meta, out))
    written += _plot_diagnostics(res, out)
    return written
