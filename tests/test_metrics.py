"""Exact values of the validation metrics on synthetic signals, and the reference-data loaders."""

from __future__ import annotations

import numpy as np
import pytest

from mpsjax.metrics import (
    first_impact_time,
    load_lobovsky_sensor1,
    load_martin_moyce,
    load_reference,
    moving_average,
    nrmsd,
    oscillation_measure,
    pressure_coefficient,
    score_pressure,
    surge_front_error,
    surge_front_errors,
    tau,
)


def test_lobovsky_loader() -> None:
    t, cp = load_lobovsky_sensor1()
    assert t.shape == cp.shape == (25001,)
    assert np.all(np.diff(t) > 0)
    assert t[0] > 0 and 7.0 < t[-1] < 7.2
    assert 2.5 < cp.max() < 3.5  # impact peak of sensor 1
    t2, cp2 = load_reference("lobovsky2014_H300_sensor1.csv")
    np.testing.assert_array_equal(t, t2)
    t2[0] = -1.0  # callers get copies, the cache stays intact
    assert load_lobovsky_sensor1()[0][0] > 0
    with pytest.raises(FileNotFoundError):
        load_reference("no_such_file.csv")
    with pytest.raises(ValueError, match="two-column"):
        load_reference("martin_moyce_1952_surge_front.csv")


def test_martin_moyce_loader() -> None:
    data = load_martin_moyce()
    assert set(data) == {"MM1952_n2eq2_a1.125in", "MM1952_n2eq2_a2.25in", "MM1952_a1.125in", "MM1952_a2.25in"}
    assert sum(T.size for T, _ in data.values()) == 45
    for T, Z in data.values():
        assert T.shape == Z.shape and T.ndim == 1
        assert np.all(np.diff(T) > 0) and np.all(Z >= 1.0)
    one = load_martin_moyce("MM1952_n2eq2_a2.25in")
    assert list(one) == ["MM1952_n2eq2_a2.25in"] and one["MM1952_n2eq2_a2.25in"][0].size == 15
    with pytest.raises(KeyError, match="available"):
        load_martin_moyce("nope")


def test_nondimensionalisation() -> None:
    assert tau(1.0, 9.81, 9.81) == pytest.approx(1.0)
    assert pressure_coefficient(1000 * 9.81 * 0.3, 1000.0, 9.81, 0.3) == pytest.approx(1.0)


def test_nrmsd_constant_offset() -> None:
    t_exp = np.linspace(0.0, 10.0, 1001)
    y_exp = np.sin(t_exp)
    t_num = np.linspace(-0.5, 10.5, 377)  # other sampling; interpolation error is small
    c = 0.25
    r = nrmsd(t_num, np.sin(t_num) + c, t_exp, y_exp, (2.0, 8.0))
    assert r["n"] == 601
    assert r["rmsd"] == pytest.approx(c, abs=2e-3)
    span = y_exp[200:801].max() - y_exp[200:801].min()
    assert r["range"] == pytest.approx(r["rmsd"] / span)
    assert r["max"] == pytest.approx(r["rmsd"] / np.abs(y_exp[200:801]).max())
    assert r["bias"] == pytest.approx(c / span, rel=1e-2)  # the deviation is all offset
    assert r["bias"] == pytest.approx(r["range"], rel=1e-2)


def test_nrmsd_exact_linear() -> None:
    # linear series are interpolated exactly: num - exp = 1 at every sample
    t_exp = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    y_exp = np.array([0.0, 2.0, 4.0, 6.0, 8.0])
    t_num = np.array([0.0, 4.0])
    y_num = np.array([1.0, 9.0])
    r = nrmsd(t_num, y_num, t_exp, y_exp, (1.0, 3.0))
    assert r == {"range": 0.25, "max": 1.0 / 6.0, "rmsd": 1.0, "n": 3, "bias": 0.25}
    # alternating error +-1 gives RMSD 1 as well, with the offset of one +1 left over five samples
    r = nrmsd(t_exp, y_exp + np.array([1, -1, 1, -1, 1]), t_exp, y_exp, (0.0, 4.0))
    assert r["rmsd"] == 1.0 and r["range"] == 1.0 / 8.0 and r["bias"] == pytest.approx(0.2 / 8.0)


def test_nrmsd_bad_windows() -> None:
    t = np.linspace(0.0, 5.0, 51)
    with pytest.raises(ValueError, match="does not cover"):
        nrmsd(t[:30], t[:30], t, t, (1.0, 4.0))  # numerical series ends at 2.9
    with pytest.raises(ValueError, match="does not cover"):
        nrmsd(t[20:], t[20:], t, t, (1.0, 4.0))  # starts at 2.0
    with pytest.raises(ValueError, match="at least 2"):
        nrmsd(t, t, t, t, (1.01, 1.05))  # no experimental sample inside
    with pytest.raises(ValueError, match="w0 < w1"):
        nrmsd(t, t, t, t, (3.0, 1.0))
    with pytest.raises(ValueError, match="non-decreasing"):
        nrmsd(t[::-1], t, t, t, (1.0, 4.0))
    # falling short by less than one numerical step is tolerated (end value held)
    r = nrmsd(t[:40], t[:40], t, t, (1.0, 3.95))
    assert r["rmsd"] < 0.05


def test_first_impact_time() -> None:
    t = np.array([0.0, 1.0, 2.0, 3.0])
    y = np.array([0.0, 0.0, 4.0, 1.0])
    assert first_impact_time(t, y, 1.0) == pytest.approx(1.25)
    assert first_impact_time(t, y, 4.0) == pytest.approx(2.0)
    assert first_impact_time(t, y, -1.0) == 0.0
    assert np.isnan(first_impact_time(t, y, 5.0))


def test_p1_score_splits_into_offset_and_what_the_oscillation_leaves() -> None:
    """A Lobovsky-like Cp of the experiment + offset + fast wiggle: `bias` is the offset, `nrmsd_lowpass` the
    offset alone (the wiggle averaged out), `nrmsd` both, and sqrt(bias^2 + wiggle^2) of the range."""
    tau_e, cp_e = load_lobovsky_sensor1()
    rho, g, h = 997.0, 9.81, 0.3
    keep = tau_e <= 6.0
    offset, amp = 0.1, 0.2
    wiggle = amp * np.sin(2 * np.pi * np.arange(keep.sum()) / 20)  # period 20 samples: 1e-3 tau, far below 0.1
    cp = cp_e[keep] + offset + wiggle
    s = score_pressure(tau_e[keep] / np.sqrt(g / h), cp * rho * g * h, rho=rho, g=g, height=h,
                       reference="lobovsky2014_H300_sensor1.csv", cutoff_period=0.1)
    span = np.ptp(cp_e[(tau_e >= 3.0) & (tau_e <= 5.0)])
    assert s["bias"] == pytest.approx(offset / span, rel=1e-3)
    assert s["nrmsd_lowpass"] == pytest.approx(offset / span, rel=2e-2)  # what the moving average leaves
    assert s["nrmsd"] == pytest.approx(np.hypot(offset, amp / np.sqrt(2)) / span, rel=1e-2)
    # a series that ends inside the window's last half cutoff has no low-pass score, but keeps the others
    short = tau_e <= 5.02
    s2 = score_pressure(tau_e[short] / np.sqrt(g / h), (cp_e[short] + offset) * rho * g * h, rho=rho, g=g,
                        height=h, reference="lobovsky2014_H300_sensor1.csv", cutoff_period=0.1)
    assert np.isnan(s2["nrmsd_lowpass"]) and np.isfinite(s2["nrmsd"])


def test_moving_average_keeps_slow_signals_and_drops_the_ends() -> None:
    dt = 1e-3
    t = np.arange(0.0, 2.0 + dt / 2, dt)
    tl, low = moving_average(t, 3.0 + t + 0.5 * np.sin(2 * np.pi * t / (10 * dt)), 0.05)
    assert tl[0] == pytest.approx(0.025, abs=dt) and tl[-1] == pytest.approx(1.975, abs=dt)
    # the linear part passes; the 10-step wiggle leaves at most one sample's worth of its 0.5 in the 51-sample mean
    assert np.max(np.abs(low - (3.0 + tl))) < 0.5 / 50
    with pytest.raises(ValueError, match="cutoff"):
        moving_average(t, t, 0.0)
    with pytest.raises(ValueError, match="covers the whole"):
        moving_average(t[:20], t[:20], 0.05)


def test_oscillation_measure() -> None:
    dt = 1e-3
    t = np.arange(0.0, 4.0 + dt / 2, dt)
    smooth = np.sin(2 * np.pi * t / 2.0)  # period 2 s
    cutoff = 0.05
    quiet = oscillation_measure(t, smooth, (0.5, 3.5), cutoff)
    assert quiet < 1e-3
    rng = np.random.default_rng(0)
    noise = 0.1 * rng.standard_normal(t.size)
    noisy = oscillation_measure(t, smooth + noise, (0.5, 3.5), cutoff)
    assert noisy == pytest.approx(0.1, rel=0.1)  # white noise passes the high-pass almost entirely
    # a fast oscillation (period 10 steps) of amplitude A gives RMS A/sqrt(2)
    wiggle = 0.2 * np.sin(2 * np.pi * t / (10 * dt))
    assert oscillation_measure(t, smooth + wiggle, (0.5, 3.5), cutoff) == pytest.approx(
        0.2 / np.sqrt(2), rel=0.05
    )
    with pytest.raises(ValueError):
        oscillation_measure(t, smooth, (0.5, 0.55), cutoff)  # window shorter than two cutoffs
    with pytest.raises(ValueError, match="cover"):
        oscillation_measure(t[:1000], smooth[:1000], (0.5, 3.5), cutoff)
    bad = smooth.copy()
    bad[2000] = np.nan
    assert np.isnan(oscillation_measure(t, bad, (0.5, 3.5), cutoff))


def test_surge_front_error() -> None:
    T_num = np.linspace(0.0, 3.0, 31)
    Z_num = 1.0 + T_num  # linear: interpolation exact
    T_exp = np.array([0.5, 1.0, 2.0, 4.0])  # 4.0 lies outside the numerical range and is ignored
    Z_exp = np.array([1.5, 2.2, 3.0, 99.0])
    r = surge_front_errors(T_num, Z_num, T_exp, Z_exp)
    assert r["n"] == 3
    assert r["max"] == pytest.approx(0.2 / 2.2)
    assert r["mean"] == pytest.approx((0.2 / 2.2) / 3)
    assert surge_front_error(T_num, Z_num, T_exp, Z_exp) == pytest.approx(0.2 / 2.2)
    with pytest.raises(ValueError, match="numerical range"):
        surge_front_error(T_num, Z_num, np.array([5.0, 6.0]), np.array([1.0, 2.0]))
