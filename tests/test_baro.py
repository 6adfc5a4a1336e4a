"""The barometer and its fusion: zeroed on the pad, noise as configured, and it holds the EKF's height near
the anchors' plane, where UWB ranges barely observe it (take-off and landing)."""

from __future__ import annotations

import dataclasses

import numpy as np

from flightsim.interfaces import BodyState
from flightsim.mission import load_mission
from flightsim.sensors.baro import BaroConfig, Barometer
from flightsim.simulate import simulate


def test_barometer_reads_height_above_the_pad_with_its_noise():
    cfg = BaroConfig(noise_sigma_m=0.1, drift_random_walk=0.0, rate_hz=20.0)
    baro = Barometer(cfg, np.random.default_rng(0), pad_height_m=0.4)
    state = BodyState(t=0.0)
    state.position_m = np.array([1.0, 2.0, 10.4])
    readings = []
    for k in range(4000):
        state.t = k * 0.01
        m = baro.measure(state)
        if m is not None:
            readings.append(m.height_m)
    readings = np.array(readings)
    assert len(readings) == 800  # 20 Hz over 40 s
    assert abs(readings.mean() - 10.0) < 0.01
    assert abs(readings.std() - 0.1) < 0.01


def test_fused_height_stays_tight_near_the_ground_in_gusts(tiny_mission):
    cfg = load_mission(tiny_mission)
    cfg = dataclasses.replace(
        cfg,
        sim=dataclasses.replace(cfg.sim, nlos=False),
        wind=dataclasses.replace(cfg.wind, preset="gusty"),
    )
    tr = simulate(cfg).agents[0].track.arrays()
    low = (tr["phase"] != "ground") & (tr["truth"][:, 2] < 3.0)
    assert low.sum() > 50
    z_err = np.abs(tr["estimate"][low, 2] - tr["truth"][low, 2])
    assert z_err.max() < 0.3, z_err.max()
