"""Validation metrics: reference data loaders and error measures between numerical and experimental series.

Conventions: the dam-break pressure reference (Lobovsky et al. 2014, H = 300 mm, sensor 1) is given as
tau = t*sqrt(g/H) against Cp = p/(rho*g*H); the surge-front reference (Martin & Moyce 1952) as
T = t*sqrt(2g/a) against Z = z/a, with a the initial column width and z the front distance from the back wall.
"""

from __future__ import annotations

import csv
import functools
import io
from importlib import resources
from pathlib import Path

import numpy as np

__all__ = [
    "LOBOVSKY_SENSOR1",
    "MARTIN_MOYCE",
    "first_impact_time",
    "load_lobovsky_sensor1",
    "load_martin_moyce",
    "load_reference",
    "moving_average",
    "nrmsd",
    "oscillation_measure",
    "pressure_coefficient",
    "score_pressure",
    "surge_front_error",
    "surge_front_errors",
    "tau",
]

LOBOVSKY_SENSOR1 = "lobovsky2014_H300_sensor1.csv"
MARTIN_MOYCE = "martin_moyce_1952_surge_front.csv"


def _data_text(name: str) -> str:
    """Text of a file in mpsjax/data, or of ``name`` itself when it is a path to an existing file."""
    p = Path(name)
    if len(p.parts) > 1 and p.is_file():
        return p.read_text()
    res = resources.files("mpsjax").joinpath("data").joinpath(name)
    if not res.is_file():
        raise FileNotFoundError(f"reference data {name!r} not found in mpsjax/data")
    return res.read_text()


@functools.lru_cache(maxsize=16)
def _load_two_column(name: str) -> tuple[np.ndarray, np.ndarray]:
    text = _data_text(name)
    header = text.split("\n", 1)[0].strip().split(",")
    if len(header) != 2:
        raise ValueError(f"{name}: expected a two-column csv (e.g. tau,cp), header is {header}")
    data = np.loadtxt(io.StringIO(text), delimiter=",", skiprows=1, dtype=np.float64, ndmin=2)
    data = data[np.all(np.isfinite(data), axis=1)]
    order = np.argsort(data[:, 0], kind="stable")
    x, y = data[order, 0], data[order, 1]
    x.setflags(write=False)
    y.setflags(write=False)
    return x, y


def load_reference(name: str) -> tuple[np.ndarray, np.ndarray]:
    """Load a two-column csv (header, then e.g. tau,cp) from mpsjax/data by file name; sorted by column 1."""
    x, y = _load_two_column(name)
    return x.copy(), y.copy()


def load_lobovsky_sensor1() -> tuple[np.ndarray, np.ndarray]:
    """Lobovsky et al. (2014) H = 300 mm, sensor 1: (tau = t*sqrt(g/H), Cp = p/(rho*g*H))."""
    return load_reference(LOBOVSKY_SENSOR1)


def load_martin_moyce(series: str | None = None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Martin & Moyce (1952) surge-front points as {series: (T, Z)}, each sorted by T.

    ``series`` selects one series (KeyError listing the available ones if absent); None returns all.
    """
    rows = csv.DictReader(io.StringIO(_data_text(MARTIN_MOYCE)))
    points: dict[str, list[tuple[float, float]]] = {}
    for row in rows:
        if row.get("kind", "experiment") != "experiment":
            continue
        points.setdefault(row["series"], []).append(
            (float(row["T_t_sqrt_2g_over_a"]), float(row["Z_z_over_a"]))
        )
    out = {}
    for key, pts in points.items():
        arr = np.array(sorted(pts), dtype=np.float64)
        out[key] = (arr[:, 0], arr[:, 1])
    if series is None:
        return out
    if series not in out:
        raise KeyError(f"Martin & Moyce series {series!r} not found; available: {sorted(out)}")
    return {series: out[series]}


def tau(t: np.ndarray | float, g: float, height: float) -> np.ndarray:
    """Dimensionless time tau = t*sqrt(g/H)."""
    return np.asarray(t, dtype=np.float64) * np.sqrt(g / height)


def pressure_coefficient(p: np.ndarray | float, rho: float, g: float, height: float) -> np.ndarray:
    """Pressure coefficient Cp = p/(rho*g*H)."""
    return np.asarray(p, dtype=np.float64) / (rho * g * height)


def _check_series(name: str, t: np.ndarray, y: np.ndarray) -> None:
    if t.ndim != 1 or t.shape != y.shape:
        raise ValueError(f"{name}: time and values must be 1-D of equal length, got {t.shape} and {y.shape}")
    if t.size >= 2 and np.any(np.diff(t) < 0):
        raise ValueError(f"{name}: time must be non-decreasing")


def nrmsd(
    t_num: np.ndarray,
    y_num: np.ndarray,
    t_exp: np.ndarray,
    y_exp: np.ndarray,
    window: tuple[float, float],
) -> dict[str, float]:
    """Normalised root-mean-square deviation of a numerical series from experiment within ``window``.

    Evaluated on the experimental samples with t_exp in [w0, w1] (non-finite ones dropped); the numerical
    series is linearly interpolated to them. RMSD = sqrt(mean((num - exp)^2)). Returns
    {"range": RMSD/(max - min of exp), "max": RMSD/max|exp|, "rmsd": RMSD, "n": number of samples,
    "bias": mean(num - exp)/(max - min of exp)}: the part of "range" that is a constant offset, since
    range^2 = bias^2 + (the rest)^2.
    A numerical series falling short of the window samples by at most one of its own median time steps is
    accepted (its end value is held); anything shorter raises ValueError, as does a window with < 2 samples.
    NaN in the numerical series (a diverged run) propagates into the result.
    """
    tn, yn = np.asarray(t_num, dtype=np.float64), np.asarray(y_num, dtype=np.float64)
    te, ye = np.asarray(t_exp, dtype=np.float64), np.asarray(y_exp, dtype=np.float64)
    _check_series("numerical series", tn, yn)
    if te.shape != ye.shape or te.ndim != 1:
        raise ValueError(f"experimental series: shapes differ or not 1-D: {te.shape}, {ye.shape}")
    w0, w1 = (float(w) for w in window)
    if not w1 > w0:
        raise ValueError(f"window must satisfy w0 < w1, got {window}")
    mask = (te >= w0) & (te <= w1) & np.isfinite(te) & np.isfinite(ye)
    n = int(mask.sum())
    if n < 2:
        raise ValueError(f"window {window} holds {n} experimental samples; need at least 2")
    if tn.size < 2:
        raise ValueError("numerical series needs at least 2 samples")
    ts, ys = te[mask], ye[mask]
    slack = float(np.median(np.diff(tn)))
    if tn[0] > ts[0] + slack or tn[-1] < ts[-1] - slack:
        raise ValueError(
            f"numerical series spans [{tn[0]:.6g}, {tn[-1]:.6g}] and does not cover the window {window} "
            f"(experimental samples in [{ts[0]:.6g}, {ts[-1]:.6g}])"
        )
    diff = np.interp(ts, tn, yn) - ys
    rmsd = float(np.sqrt(np.mean(diff**2)))
    span = float(ys.max() - ys.min())
    peak = float(np.abs(ys).max())
    return {
        "range": rmsd / span if span > 0 else float("nan"),
        "max": rmsd / peak if peak > 0 else float("nan"),
        "rmsd": rmsd,
        "n": n,
        "bias": float(np.mean(diff)) / span if span > 0 else float("nan"),
    }


def first_impact_time(t: np.ndarray, y: np.ndarray, threshold: float) -> float:
    """First time at which y reaches ``threshold``, linearly interpolated between samples; nan if never."""
    ta, ya = np.asarray(t, dtype=np.float64), np.asarray(y, dtype=np.float64)
    _check_series("series", ta, ya)
    hits = np.flatnonzero(ya >= threshold)
    if hits.size == 0:
        return float("nan")
    i = int(hits[0])
    if i == 0:
        return float(ta[0])
    y0, y1 = ya[i - 1], ya[i]
    if not np.isfinite(y0):  # previous sample unusable: no interpolation possible
        return float(ta[i])
    return float(ta[i - 1] + (threshold - y0) / (y1 - y0) * (ta[i] - ta[i - 1]))


def oscillation_measure(
    t: np.ndarray, y: np.ndarray, window: tuple[float, float], cutoff_period: float
) -> float:
    """RMS of the high-frequency part of y over ``window``: an experiment-independent noise measure.

    y is resampled (linear interpolation) on a uniform grid with its median time step over the window;
    the low-pass part is a centred moving average of width ``cutoff_period`` (an odd number of samples),
    evaluated only where the whole averaging kernel lies inside the window; the result is the RMS of
    y minus that low-pass, in the units of y. The moving average passes periods much longer than
    cutoff_period almost unchanged (a sine of period P leaves about (pi*cutoff/P)^2/6 of its amplitude)
    and removes periods up to about cutoff_period, so spurious pressure oscillations of MPS (periods of
    a few time steps) count in full while the physical evolution barely does. Sharp physical events
    (an impact peak) inside the window also count, so pick a window after the impact or compare runs
    over the same window. Raises ValueError if the window is shorter than two cutoff periods or holds
    fewer than 3 samples; returns nan if y has non-finite values in the window.
    """
    ta, ya = np.asarray(t, dtype=np.float64), np.asarray(y, dtype=np.float64)
    _check_series("series", ta, ya)
    w0, w1 = (float(w) for w in window)
    if not w1 > w0:
        raise ValueError(f"window must satisfy w0 < w1, got {window}")
    if not cutoff_period > 0:
        raise ValueError(f"cutoff_period must be positive, got {cutoff_period}")
    if w1 - w0 < 2 * cutoff_period:
        raise ValueError(f"window {window} is shorter than two cutoff periods ({cutoff_period})")
    mask = (ta >= w0) & (ta <= w1)
    if mask.sum() < 3:
        raise ValueError(f"window {window} holds fewer than 3 samples")
    dt = float(np.median(np.diff(ta[mask])))
    if not dt > 0:
        raise ValueError("series has a zero median time step in the window")
    if ta[0] > w0 + dt or ta[-1] < w1 - dt:
        raise ValueError(f"series spans [{ta[0]:.6g}, {ta[-1]:.6g}] and does not cover the window {window}")
    if not np.all(np.isfinite(ya[mask])):
        return float("nan")
    n = int(np.floor((w1 - w0) / dt)) + 1
    grid = w0 + dt * np.arange(n)
    yu = np.interp(grid, ta, ya)
    width = _odd_width(cutoff_period, dt)
    if width >= n:
        raise ValueError("cutoff_period covers the whole window")
    low = np.convolve(yu, np.full(width, 1.0 / width), mode="valid")
    half = width // 2
    high = yu[half : n - half] - low
    return float(np.sqrt(np.mean(high**2)))


def _odd_width(cutoff_period: float, dt: float) -> int:
    """Samples of a centred moving average of length ``cutoff_period`` at step dt: odd, at least 1."""
    width = max(1, round(cutoff_period / dt))
    return width + 1 - width % 2


def moving_average(t: np.ndarray, y: np.ndarray, cutoff_period: float) -> tuple[np.ndarray, np.ndarray]:
    """The low-pass part of y that `oscillation_measure` removes: y resampled on a uniform grid with its
    median time step, then a centred moving average over ``cutoff_period``. Returns (times, values) only where
    the whole averaging kernel lies inside the series, so the ends lose cutoff_period/2 each."""
    ta, ya = np.asarray(t, dtype=np.float64), np.asarray(y, dtype=np.float64)
    _check_series("series", ta, ya)
    if not cutoff_period > 0:
        raise ValueError(f"cutoff_period must be positive, got {cutoff_period}")
    dt = float(np.median(np.diff(ta))) if ta.size > 1 else 0.0
    if not dt > 0:
        raise ValueError("series needs at least 2 samples and a positive median time step")
    n = int(np.floor((ta[-1] - ta[0]) / dt)) + 1
    grid = ta[0] + dt * np.arange(n)
    width = _odd_width(cutoff_period, dt)
    if width >= n:
        raise ValueError(f"cutoff_period {cutoff_period} covers the whole series")
    low = np.convolve(np.interp(grid, ta, ya), np.full(width, 1.0 / width), mode="valid")
    half = width // 2
    return grid[half : n - half], low


def surge_front_errors(
    T_num: np.ndarray, Z_num: np.ndarray, T_exp: np.ndarray, Z_exp: np.ndarray
) -> dict[str, float]:
    """Relative errors |Z_num(T) - Z_exp|/|Z_exp| at the experimental points inside the numerical T range.

    Z_num is linearly interpolated to the experimental T. Returns {"max", "mean", "n"}; ValueError if no
    experimental point lies inside the numerical range.
    """
    tn, zn = np.asarray(T_num, dtype=np.float64), np.asarray(Z_num, dtype=np.float64)
    te, ze = np.asarray(T_exp, dtype=np.float64), np.asarray(Z_exp, dtype=np.float64)
    _check_series("numerical surge front", tn, zn)
    if te.shape != ze.shape or te.ndim != 1:
        raise ValueError(f"experimental series: shapes differ or not 1-D: {te.shape}, {ze.shape}")
    if tn.size == 0:
        raise ValueError("numerical surge front is empty")
    mask = (te >= tn[0]) & (te <= tn[-1]) & np.isfinite(ze)
    if not mask.any():
        raise ValueError(f"no experimental point with T in the numerical range [{tn[0]:.4g}, {tn[-1]:.4g}]")
    rel = np.abs(np.interp(te[mask], tn, zn) - ze[mask]) / np.abs(ze[mask])
    return {"max": float(rel.max()), "mean": float(rel.mean()), "n": int(mask.sum())}


def surge_front_error(T_num: np.ndarray, Z_num: np.ndarray, T_exp: np.ndarray, Z_exp: np.ndarray) -> float:
    """Maximum relative error of the surge front Z over the experimental points in the numerical T range."""
    return surge_front_errors(T_num, Z_num, T_exp, Z_exp)["max"]


def hydrostatic_profile_error(position: np.ndarray, pressure: np.ndarray, kind: np.ndarray, depth: float,
                              l0: float, rho_g: float, x_range: tuple[float, float]) -> np.ndarray:
    """(p - rho g (H - l0/2 - y)) / (rho g H) of fluid particles with x in x_range and y < H - 2 l0.

    The Dirichlet (p = 0) layer of a calm surface is the top particle row, l0/2 below H, hence H - l0/2.
    """
    pos, p = np.asarray(position), np.asarray(pressure)
    sel = ((np.asarray(kind) == 0) & (pos[:, 0] >= x_range[0]) & (pos[:, 0] <= x_range[1])
           & (pos[:, 1] < depth - 2 * l0))
    return (p[sel] - rho_g * (depth - l0 / 2 - pos[sel, 1])) / (rho_g * depth)


def hydrostatic_errors(path, depth: float, x_range: tuple[float, float], probe: str = "bottom") -> dict[str, float]:
    """Hydrostatic check of a result.h5 over the second half of the run, relative to rho g H.

    `bottom`: time mean of the probe; `bottom_std`: its std/mean; `profile_mean` / `profile_max`: mean and largest
    |error| of `hydrostatic_profile_error` over the snapshots of the second half (fluid particles in x_range).
    """
    from mpsjax.io import read_result, read_snapshot

    res = read_result(path)
    rho_g = float(res.attrs["rho"]) * float(res.attrs["g"])
    l0 = float(res.attrs["particle_spacing"])
    t, p = res.probes[probe]
    late = t > t[-1] / 2
    errs = []
    for name, ts in zip(res.snapshot_names, res.snapshot_times, strict=True):
        if ts > t[-1] / 2:
            snap = read_snapshot(path, name)
            errs.append(hydrostatic_profile_error(snap["position"], snap["pressure"], snap["kind"], depth, l0,
                                                  rho_g, x_range))
    err = np.concatenate(errs)
    return {"bottom": float(p[late].mean() / (rho_g * depth)), "bottom_std": float(p[late].std() / p[late].mean()),
            "profile_mean": float(err.mean()), "profile_max": float(np.abs(err).max()), "snapshots": len(errs)}


def score_pressure(t: np.ndarray, p: np.ndarray, *, rho: float, g: float, height: float,
                   reference: str | None = None, window: tuple[float, float] = (3.0, 5.0),
                   cutoff_period: float = 0.1) -> dict[str, float]:
    """Scores of one wall-pressure series in Cp(tau): NRMSD against `reference` (a tau,cp csv) over `window`,
    the oscillation measure over `window` (cutoff in tau), the peak Cp and its tau, and the first tau where
    Cp reaches 0.5. The NRMSD is split in two parts: "bias", its constant offset (mean of num - exp over the
    range), and "nrmsd_lowpass", the NRMSD of the series' `moving_average` over `cutoff_period`, i.e. what is
    left once the oscillation is averaged out (nan where the series does not reach half a cutoff beyond the
    window). Values that cannot be computed (no reference, window not covered) are nan."""
    ta, cp = tau(t, g, height), pressure_coefficient(p, rho, g, height)
    out = {"nrmsd": float("nan"), "nrmsd_max": float("nan"), "bias": float("nan"), "nrmsd_lowpass": float("nan"),
           "oscillation": float("nan"), "peak_cp": float("nan"), "peak_tau": float("nan"),
           "impact_tau": float("nan")}
    if ta.size == 0:
        return out
    finite = np.isfinite(cp)
    if finite.any():
        k = int(np.argmax(np.where(finite, cp, -np.inf)))
        out["peak_cp"], out["peak_tau"] = float(cp[k]), float(ta[k])
    out["impact_tau"] = first_impact_time(ta, cp, 0.5)
    covered = ta.size >= 3 and ta[0] <= window[0] and ta[-1] >= window[1] - float(np.median(np.diff(ta)))
    if not covered:
        return out
    if reference is not None:
        ref = load_reference(reference)
        err = nrmsd(ta, cp, *ref, window)
        out["nrmsd"], out["nrmsd_max"], out["bias"] = err["range"], err["max"], err["bias"]
        tl, low = moving_average(ta, cp, cutoff_period)
        if tl[0] <= window[0] and tl[-1] >= window[1]:
            out["nrmsd_lowpass"] = nrmsd(tl, low, *ref, window)["range"]
    out["oscillation"] = oscillation_measure(ta, cp, window, cutoff_period)
    return out
