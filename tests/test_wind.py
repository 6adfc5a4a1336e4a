"""Wind model: presets, reproducibility, Dryden statistics against MIL-F-8785C, mean profile and gusts."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import expm, solve_continuous_lyapunov
from scipy.signal import tf2ss, welch

from aerial_common.config import from_dict
from aerial_common.errors import ConfigError
from flightsim.world.wind import (
    FT_M,
    KT_MPS,
    CalmWind,
    SiteWind,
    WindConfig,
    _second_order_filter,
    discrete_gust_shape,
    dryden_low_altitude,
    make_wind,
)


def _series(wind, times: np.ndarray, position_m) -> np.ndarray:
    pos = np.asarray(position_m, dtype=float)
    return np.array([wind.velocity(float(t), pos) for t in times])


def test_calm_preset_is_zero() -> None:
    wind = make_wind(WindConfig(), np.random.default_rng(0))
    assert isinstance(wind, CalmWind)
    for t, z in [(0.0, 0.0), (10.0, 30.0), (500.0, 120.0)]:
        np.testing.assert_array_equal(wind.velocity(t, np.array([5.0, -3.0, z])), np.zeros(3))


def test_seeded_wind_reproduces_exactly_and_seeds_differ() -> None:
    cfg = WindConfig(preset="gusty")
    times = np.arange(0.0, 120.0, 0.05)
    a = _series(make_wind(cfg, np.random.default_rng(7)), times, [0.0, 0.0, 30.0])
    b = _series(make_wind(cfg, np.random.default_rng(7)), times, [0.0, 0.0, 30.0])
    c = _series(make_wind(cfg, np.random.default_rng(8)), times, [0.0, 0.0, 30.0])
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0.5


def test_time_must_not_go_back() -> None:
    wind = make_wind(WindConfig(preset="light"), np.random.default_rng(0))
    wind.velocity(2.0, np.array([0.0, 0.0, 10.0]))
    with pytest.raises(ValueError, match="must not go back"):
        wind.velocity(1.0, np.array([0.0, 0.0, 10.0]))


def test_dryden_formulas_low_altitude() -> None:
    # Hand evaluation of MIL-F-8785C at h = 100 ft, W20 = 30 kt (moderate).
    h_ft, w20 = 100.0, 30.0 * KT_MPS
    sigma, scale = dryden_low_altitude(h_ft * FT_M, w20)
    base = 0.177 + 0.000823 * 100.0
    assert scale[2] == pytest.approx(100.0 * FT_M)
    assert scale[0] == scale[1] == pytest.approx(100.0 / base**1.2 * FT_M)
    assert sigma[2] == pytest.approx(0.1 * w20)
    assert sigma[0] == sigma[1] == pytest.approx(0.1 * w20 / base**0.4)
    assert scale[0] / FT_M == pytest.approx(505.6, rel=1e-3)  # L_u ≈ 506 ft, not the 1797 value
    # Clamped below 10 ft.
    np.testing.assert_allclose(dryden_low_altitude(0.5, w20)[1], dryden_low_altitude(10.0 * FT_M, w20)[1])


@pytest.mark.parametrize("t_s", [0.05, 0.3, 2.0, 30.0, 400.0])
def test_second_order_filter_is_the_exact_sampled_process(t_s: float) -> None:
    # A_d written out (double pole) equals scipy's matrix exponential; the state stays unit-white and the
    # output has unit variance, against the Lyapunov solution of the original (1 + √3 T s)/(1 + T s)² form.
    dt = 0.01
    a_d, l_q, c_n = _second_order_filter(t_s, dt)
    a, b, c, _ = tf2ss([math.sqrt(3.0) * t_s, 1.0], [t_s * t_s, 2.0 * t_s, 1.0])
    p = solve_continuous_lyapunov(a, -b @ b.T)
    l_p = np.linalg.cholesky(p)
    a_n = np.linalg.solve(l_p, a @ l_p)
    ad = np.array(a_d).reshape(2, 2)
    np.testing.assert_allclose(ad, expm(a_n * dt), rtol=0.0, atol=1e-13)
    lq = np.array([[l_q[0], 0.0], [l_q[1], l_q[2]]])
    np.testing.assert_allclose(ad @ ad.T + lq @ lq.T, np.eye(2), atol=1e-12)
    assert float(np.dot(c_n, c_n)) == pytest.approx(1.0)


# A long turbulence record at the lowest valid height in a 10 m/s wind: short time constants
# (T_u = L_u / V ≈ 2.3 s, T_w ≈ 0.3 s) so a 2400 s run holds ~1000 correlation times of u.
_STATS_H = 10.0 * FT_M
_STATS_V = 10.0
_STATS_DT = 0.05


@pytest.fixture(scope="module")
def turbulence_record() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    cfg = WindConfig(preset="calm", mean_speed_mps=_STATS_V, toward_deg=60.0, turbulence="moderate")
    wind = make_wind(cfg, np.random.default_rng(2024))
    times = np.arange(0.0, 2400.0, _STATS_DT)
    v_site = _series(wind, times, [0.0, 0.0, _STATS_H])
    # Back into the wind-aligned frame: u along 60°, v to its left, w up.
    c, s = math.cos(math.radians(60.0)), math.sin(math.radians(60.0))
    u = v_site[:, 0] * c + v_site[:, 1] * s - _STATS_V
    v = -v_site[:, 0] * s + v_site[:, 1] * c
    return u, v, v_site[:, 2]


def test_dryden_standard_deviations(turbulence_record) -> None:
    sigma, _ = dryden_low_altitude(_STATS_H, 30.0 * KT_MPS)
    stds = np.array([comp.std() for comp in turbulence_record])
    np.testing.assert_allclose(stds, sigma, rtol=0.10)


def test_mean_wind_direction_with_turbulence(turbulence_record) -> None:
    u, v, w = turbulence_record
    assert abs(u.mean()) < 0.3  # σ_u ≈ 2.9 m/s; the record's mean error is ~0.1 m/s
    assert abs(v.mean()) < 0.3
    assert abs(w.mean()) < 0.1


def test_u_autocorrelation_time_is_scale_length_over_speed(turbulence_record) -> None:
    u = turbulence_record[0]
    _, scale = dryden_low_altitude(_STATS_H, 1.0)
    t_expected = scale[0] / _STATS_V
    x = u - u.mean()
    n = len(x)
    spec = np.fft.rfft(x, 2 * n)
    acf = np.fft.irfft(spec * np.conj(spec))[:n] / (x.var() * np.arange(n, 0, -1))
    lags = np.arange(n) * _STATS_DT
    sel = lags <= 1.5 * t_expected
    # Dryden u: R(τ) = σ² exp(−τ V / L_u); least-squares slope of log R through the origin.
    slope = np.sum(lags[sel] * np.log(np.clip(acf[sel], 1e-6, None))) / np.sum(lags[sel] ** 2)
    assert -1.0 / slope == pytest.approx(t_expected, rel=0.15)


@pytest.mark.parametrize("component", [1, 2])
def test_v_w_spectra_follow_dryden_form(turbulence_record, component: int) -> None:
    y = turbulence_record[component]
    sigma, scale = dryden_low_altitude(_STATS_H, 30.0 * KT_MPS)
    s, big_l = sigma[component], scale[component]
    f, pxx = welch(y, fs=1.0 / _STATS_DT, nperseg=4096)
    omega = 2.0 * np.pi * f
    x2 = (big_l * omega / _STATS_V) ** 2
    # One-sided Dryden PSD in rad/s (∫₀^∞ Φ dω = σ²), converted to per Hz.
    phi = s**2 * big_l / (np.pi * _STATS_V) * (1.0 + 3.0 * x2) / (1.0 + x2) ** 2
    model = 2.0 * np.pi * phi
    corner_hz = _STATS_V / (2.0 * np.pi * big_l)
    # Bands from a quarter of the corner frequency up (the lowest Welch bins carry window leakage).
    for lo, hi in [
        (0.25 * corner_hz, corner_hz),
        (corner_hz, 4.0 * corner_hz),
        (4.0 * corner_hz, 16.0 * corner_hz),
    ]:
        band = (f >= lo) & (f < hi)
        assert band.sum() >= 5
        ratio = pxx[band].mean() / model[band].mean()
        assert ratio == pytest.approx(1.0, abs=0.2), (lo, hi, ratio)


def test_mean_wind_profile_and_direction() -> None:
    cfg = WindConfig(
        preset="calm", mean_speed_mps=5.0, toward_deg=30.0, shear_exponent=0.14, ref_height_m=10.0
    )
    wind = make_wind(cfg, np.random.default_rng(0))
    direction = np.array([math.cos(math.radians(30.0)), math.sin(math.radians(30.0)), 0.0])
    np.testing.assert_allclose(wind.velocity(0.0, np.array([0.0, 0.0, 10.0])), 5.0 * direction, atol=1e-12)
    np.testing.assert_allclose(
        wind.velocity(1.0, np.array([3.0, 4.0, 40.0])), 5.0 * 4.0**0.14 * direction, atol=1e-12
    )
    # Below the 10 ft floor the profile is held, not driven to zero.
    np.testing.assert_allclose(
        wind.velocity(2.0, np.array([0.0, 0.0, 0.0])),
        5.0 * (10.0 * FT_M / 10.0) ** 0.14 * direction,
        atol=1e-12,
    )


def test_discrete_gust_shape_is_one_minus_cosine() -> None:
    ramp, hold = 2.0, 1.0
    for t in np.linspace(0.0, ramp, 9):
        assert discrete_gust_shape(t, ramp, hold) == pytest.approx(0.5 * (1.0 - math.cos(math.pi * t / ramp)))
    assert discrete_gust_shape(ramp + 0.5 * hold, ramp, hold) == 1.0
    assert discrete_gust_shape(ramp + hold + 0.5 * ramp, ramp, hold) == pytest.approx(0.5)
    assert discrete_gust_shape(2.0 * ramp + hold + 0.1, ramp, hold) == 0.0
    assert discrete_gust_shape(-0.1, ramp, hold) == 0.0


def test_gust_events_in_the_wind_field() -> None:
    # Gusts only: no mean wind, no turbulence, every gust 4 m/s along +y, full-wave 1 − cos of 3 s.
    cfg = WindConfig(
        preset="calm",
        toward_deg=90.0,
        gust_rate_per_min=2.0,
        gust_amplitude_mps=(4.0, 4.0),
        gust_ramp_s=(1.5, 1.5),
        gust_hold_s=(0.0, 0.0),
        gust_direction_spread_deg=0.0,
    )
    wind = make_wind(cfg, np.random.default_rng(3))
    assert isinstance(wind, SiteWind)
    times = np.arange(0.0, 300.0, 0.01)
    vel = _series(wind, times, [0.0, 0.0, 20.0])
    events = wind.gust_events
    assert 4 <= len(events) <= 20  # Poisson, 10 expected
    np.testing.assert_allclose(vel[:, [0, 2]], 0.0, atol=1e-12)
    isolated = [
        e
        for i, e in enumerate(events)
        if (i == 0 or events[i - 1].t_end_s < e.t_start_s)
        and (i + 1 == len(events) or events[i + 1].t_start_s > e.t_end_s)
        and e.t_end_s < times[-1]
    ]
    assert isolated
    ev = isolated[0]
    sel = (times >= ev.t_start_s) & (times <= ev.t_end_s)
    expected = 2.0 * (1.0 - np.cos(2.0 * np.pi * (times[sel] - ev.t_start_s) / 3.0))
    np.testing.assert_allclose(vel[sel, 1], expected, atol=1e-9)
    assert vel[sel, 1].max() == pytest.approx(4.0, abs=1e-3)
    assert vel[:, 1].max() <= 8.0 + 1e-9  # at most two 4 m/s gusts overlapping in this record


def test_gusty_preset_reaches_paper_peaks() -> None:
    times = np.arange(0.0, 240.0, 0.05)
    peaks = []
    for seed in range(4):
        wind = make_wind(WindConfig(preset="gusty"), np.random.default_rng(seed))
        speed = np.linalg.norm(_series(wind, times, [10.0, 0.0, 40.0]), axis=1)
        assert 5.5 < speed.mean() < 9.0
        peaks.append(speed.max())
    assert 11.0 < float(np.median(peaks)) < 15.5, peaks
    assert min(peaks) > 9.5 and max(peaks) < 19.0, peaks


def test_wind_config_overrides_and_strictness() -> None:
    cfg = from_dict({"preset": "gusty", "mean_speed_mps": 8.0, "gust_amplitude_mps": [1.0, 2.0]}, WindConfig)
    params = cfg.resolved()
    assert params.mean_speed_mps == 8.0 and params.gust_amplitude_mps == (1.0, 2.0)
    assert params.turbulence == "moderate"  # kept from the preset
    with pytest.raises(ConfigError):
        from_dict({"preset": "hurricane"}, WindConfig)
    with pytest.raises(ConfigError):
        from_dict({"preset": "gusty", "gust_amplitude_mps": [5.0, 2.0]}, WindConfig)
    with pytest.raises(ConfigError):
        from_dict({"preset": "gusty", "mean_speed": 3.0}, WindConfig)
