"""C-CPP planner and its smooth timed references, on the paper's turbine and missions."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from aerial_common.config import from_dict
from aerial_common.errors import ConfigError, UserError
from flightsim.planning.planner import (
    MissionPlan,
    PlannerConfig,
    PlanningError,
    agent_separation_m,
    min_agent_separation_m,
    plan_mission,
    slice_heights_m,
    slice_spacing_m,
    slice_structure,
)
from flightsim.planning.trajectory import SmoothTrajectory
from flightsim.world.structure import Structure, StructureConfig, build_turbine

TOWER = PlannerConfig()  # the paper's tower mission: 2 agents, Ω 7 m, 1 m/s, 8 -> 24 m
BLADE = PlannerConfig(safety_distance_m=9.0, speed_mps=1.2, z_start_m=30.0, z_end_m=45.0, n_agents=1)


@pytest.fixture(scope="module")
def turbine() -> Structure:
    return build_turbine(StructureConfig())


@pytest.fixture(scope="module")
def tower_plan(turbine: Structure) -> MissionPlan:
    plan = plan_mission(turbine, TOWER)
    print("\ntower mission:", plan.summary())
    return plan


@pytest.fixture(scope="module")
def blade_plan(turbine: Structure) -> MissionPlan:
    plan = plan_mission(turbine, BLADE)
    print("\nblade mission:", plan.summary())
    return plan


def _inspect_samples(agent, dt: float = 0.1):
    """Reference samples inside inspection segments, away from their ends by the filter's half width
    (there the filter blends in the transit legs)."""
    pad = agent.reference.pad_s
    ts = np.concatenate(
        [np.arange(s.t_start_s + pad, s.t_end_s - pad, dt) for s in agent.segments if s.label == "inspect"]
    )
    return ts, agent.reference.sample_many(ts)


def _closest(mesh: trimesh.Trimesh, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest mesh points and distances (open3d, a scene of its own)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)),
    )
    closest = scene.compute_closest_points(o3d.core.Tensor(pts.astype(np.float32)))["points"].numpy()
    return closest.astype(float), np.linalg.norm(closest - pts, axis=1)


# ------------------------------------------------------------------------------------------- slicing


def test_slice_spacing_equals_formula() -> None:
    dl = 7.0 / 1.0 * math.tan(math.radians(60.0) / 2.0)
    assert slice_spacing_m(TOWER) == pytest.approx(dl)
    z = slice_heights_m(TOWER)
    steps = np.diff(z)
    np.testing.assert_allclose(steps[:-1], dl, atol=1e-9)
    assert 0.0 < steps[-1] <= dl + 1e-9
    assert z[0] == TOWER.z_start_m and z[-1] == pytest.approx(TOWER.z_end_m)
    # β = 2 (75 % vertical overlap) halves the step.
    assert slice_spacing_m(PlannerConfig(overlap_beta=2.0)) == pytest.approx(dl / 2.0)


def test_branch_counts(turbine: Structure, tower_plan: MissionPlan) -> None:
    assert [s.n_branches for s in tower_plan.slices] == [1] * len(tower_plan.slices)
    # The lower blade hangs to ~42.3 m: just above it a slice cuts the tower and the blade tip, whose
    # Ω offsets intersect — two raw branches, one path group.
    for z in (43.5, 45.0):
        info = slice_structure(turbine, z, BLADE)
        assert info.n_branches == 2, z
        assert info.n_groups == 1
        assert sorted(p for parts in info.branch_parts for p in parts) == ["blade1", "tower"]
    # Through the rotor above the hub: the two upper blades, 17 m apart. At 70 m the nacelle lies 3.8 m
    # below, inside Ω = 7 m, so the 3-D offset joins the blades into one group; at 74 m it does not.
    info = slice_structure(turbine, 70.0, TOWER)
    assert info.n_branches >= 2
    assert {p for parts in info.branch_parts for p in parts} == {"blade2", "blade3"}
    assert info.n_groups == 1
    info = slice_structure(turbine, 74.0, TOWER)
    assert info.n_branches == 2 and info.n_groups == 2


def test_path_points_at_safety_distance(
    turbine: Structure, tower_plan: MissionPlan, blade_plan: MissionPlan
) -> None:
    for plan in (tower_plan, blade_plan):
        omega = plan.config.safety_distance_m
        slice_z = np.array([s.z_m for s in plan.slices])
        for agent in plan.agents:
            wp = agent.waypoints_m
            on_slice = (np.array(agent.labels) == "inspect") & (
                np.min(np.abs(wp[:, 2:3] - slice_z[None, :]), axis=1) < 1e-6
            )
            pts = wp[on_slice][::5]
            _, dist = _closest(turbine.mesh, pts)
            assert len(pts) > 50
            np.testing.assert_allclose(dist, omega, atol=0.03)
            # The flown reference (corners rounded by the filter) stays within a few cm of Ω on the slices.
            ts, s = _inspect_samples(agent, 0.5)
            at_slice = np.min(np.abs(s.position_m[:, 2:3] - slice_z[None, :]), axis=1) < 0.01
            _, d_ref = _closest(turbine.mesh, s.position_m[at_slice])
            assert d_ref.min() > omega - 0.15 and d_ref.max() < omega + 0.6


# ----------------------------------------------------------------------------------------- missions


def test_tower_agents_on_opposite_sides(tower_plan: MissionPlan) -> None:
    a1, a2 = tower_plan.agents
    assert sorted(a.work[-10:] for a in (a1, a2)) == ["arc 1 of 2", "arc 2 of 2"]
    ts, sep = agent_separation_m(tower_plan, 0.25)
    both = (a1.label_at(ts) == "inspect") & (a2.label_at(ts) == "inspect")
    omega = TOWER.safety_distance_m
    assert both.mean() > 0.5
    # Opposite sides of a ~1.9 m radius tower at Ω: about 2(Ω + r) apart throughout.
    assert np.quantile(sep[both], 0.05) > 2 * omega + 2.0
    assert min_agent_separation_m(tower_plan) > 2 * omega
    # Agents take off from their own homes on the ground and land there.
    for a in tower_plan.agents:
        start = a.reference.sample(0.0).position_m
        end = a.reference.sample(a.flight_time_s).position_m
        np.testing.assert_allclose(start, [*a.home_xy_m, 0.0], atol=1e-9)
        np.testing.assert_allclose(end, [*a.home_xy_m, 0.0], atol=1e-9)
        assert [s.label for s in a.segments] == ["takeoff", "transit", "inspect", "transit", "landing"]


def test_mission_durations_in_paper_ballpark(tower_plan: MissionPlan, blade_plan: MissionPlan) -> None:
    # Paper: tower 144 s (2 agents, 8 -> 24 m), blade 206 s (1 agent, 30 -> 45 m). The paper does not say
    # what its times include; compare the inspection part, with a generous band.
    for plan, paper in ((tower_plan, 144.0), (blade_plan, 206.0)):
        ins = [a.inspection_time_s for a in plan.agents]
        print(f"inspection {ins} s, flight {[a.flight_time_s for a in plan.agents]} s, paper {paper} s")
        assert 0.7 * paper < max(ins) < 1.4 * paper
    t1, t2 = (a.inspection_time_s for a in tower_plan.agents)
    assert t1 == pytest.approx(t2, rel=1e-6)


def test_blade_mission_merges_tower_and_tip(blade_plan: MissionPlan) -> None:
    top = blade_plan.slices[-1]
    assert top.z_m == pytest.approx(45.0) and top.n_branches == 2 and top.n_groups == 1
    assert any("2 raw branches" in n for n in blade_plan.notes)
    assert blade_plan.agents[0].min_clearance_m > 0.97 * BLADE.safety_distance_m


def test_several_columns_assigned_whole(turbine: Structure) -> None:
    # Above the hub the two upper blades are separate columns: two agents get one each (balanced), one
    # agent flies both with a collision-free transit between them.
    cfg = PlannerConfig(safety_distance_m=5.0, z_start_m=72.0, z_end_m=76.0, n_agents=2)
    two = plan_mission(turbine, cfg)
    works = sorted(a.work for a in two.agents)
    assert works[0].startswith("column 1 (blade") and works[1].startswith("column 2 (blade")
    assert "arc" not in works[0]
    f = [a.flight_time_s for a in two.agents]
    assert max(f) / min(f) < 1.3
    # Both blades' offsets reach towards the rotor centre at 72 m; the plan says they come close.
    assert any("not deconflicted" in n for n in two.notes)
    one = plan_mission(
        turbine, PlannerConfig(safety_distance_m=5.0, z_start_m=72.0, z_end_m=76.0, n_agents=1)
    )
    assert one.agents[0].work.count("column") == 2
    assert one.agents[0].min_clearance_m > 0.9 * 5.0
    assert one.agents[0].flight_time_s > max(f)


# -------------------------------------------------------------------------------------- trajectories


def test_reference_is_continuous(tower_plan: MissionPlan) -> None:
    a = tower_plan.agents[0]
    ref = a.reference
    dt = 1e-3
    ts = np.arange(0.0, ref.duration_s, dt)
    s = ref.sample_many(ts)
    for x, dx, tol in ((s.position_m, s.velocity_mps, 1e-4), (s.velocity_mps, s.acceleration_mps2, 2e-3)):
        fd = np.diff(x, axis=0) / dt
        mid = 0.5 * (dx[1:] + dx[:-1])
        assert np.abs(fd - mid).max() < tol
    # No jumps anywhere (finite jerk) and bounded acceleration.
    jerk = np.linalg.norm(np.diff(s.acceleration_mps2, axis=0), axis=1) / dt
    assert jerk.max() < 5.0
    assert np.linalg.norm(s.acceleration_mps2, axis=1).max() < 1.15 * TOWER.max_accel_mps2
    # Yaw is unwrapped, smooth and its rate bounded.
    assert np.abs(np.diff(s.yaw_rad)).max() < 1e-3
    assert np.abs(np.diff(s.yaw_rad) / dt - 0.5 * (s.yaw_rate_radps[1:] + s.yaw_rate_radps[:-1])).max() < 1e-4
    assert np.abs(s.yaw_rate_radps).max() <= math.radians(TOWER.max_yaw_rate_degps) + 1e-9
    # Clamped outside [0, duration], at rest at both ends.
    before, after = ref.sample(-5.0), ref.sample(ref.duration_s + 5.0)
    np.testing.assert_allclose(before.position_m, s.position_m[0])
    assert np.linalg.norm(before.velocity_mps) == 0.0 and np.linalg.norm(after.velocity_mps) == 0.0
    np.testing.assert_allclose(after.position_m, ref.sample(ref.duration_s).position_m)


def test_inspection_speed(tower_plan: MissionPlan, blade_plan: MissionPlan) -> None:
    for plan in (tower_plan, blade_plan):
        v = plan.config.speed_mps
        for a in plan.agents:
            _, s = _inspect_samples(a)
            speed = np.linalg.norm(s.velocity_mps, axis=1)
            assert np.median(speed) == pytest.approx(v, rel=0.01)
            assert np.mean(np.abs(speed / v - 1.0) < 0.05) > 0.8  # the rest: rounded corners at the climbs
            assert speed.max() < 1.05 * v


def test_yaw_points_at_structure(
    turbine: Structure, tower_plan: MissionPlan, blade_plan: MissionPlan
) -> None:
    for plan in (tower_plan, blade_plan):
        for a in plan.agents:
            _, s = _inspect_samples(a, 0.5)
            closest, _ = _closest(turbine.mesh, s.position_m)
            d = closest - s.position_m
            bearing = np.arctan2(d[:, 1], d[:, 0])
            err = np.abs((s.yaw_rad - bearing + np.pi) % (2 * np.pi) - np.pi)
            # Largest on the blade mission's top slice, where the nearest surface switches from the tower
            # to the blade tip and yaw turns at its bounded rate.
            assert err.max() < math.radians(10.0), np.degrees(err.max())
            assert np.median(err) < math.radians(1.0)


def test_filter_known_answers() -> None:
    # A straight leg at constant speed is reproduced exactly; a circle shrinks by sinc(vT1/2R)·sinc(vT2/2R).
    r, v = 9.0, 1.0
    th = np.linspace(0.0, 4 * np.pi, 2001)
    pts = np.column_stack([r * np.cos(th), r * np.sin(th), np.full(th.size, 10.0)])
    t = th * r / v
    ref = SmoothTrajectory(t, pts, th + np.pi, (2.0, 1.0))
    s = ref.sample_many(np.linspace(0.4 * ref.duration_s, 0.6 * ref.duration_s, 50))
    expected = r * np.sinc(v * 2.0 / (2 * r) / np.pi) * np.sinc(v * 1.0 / (2 * r) / np.pi)
    np.testing.assert_allclose(np.linalg.norm(s.position_m[:, :2], axis=1), expected, atol=2e-4)
    line = SmoothTrajectory(
        [0.0, 10.0, 20.0], [[0, 0, 0], [10, 0, 0], [20, 0, 0]], [0.0, 0.0, 0.0], (2.0, 1.0)
    )
    mid = line.sample(line.pad_s + 10.0)
    np.testing.assert_allclose(mid.position_m, [10, 0, 0], atol=1e-9)
    np.testing.assert_allclose(mid.velocity_mps, [1, 0, 0], atol=1e-9)
    with pytest.raises(ValueError):
        SmoothTrajectory([0.0, 0.0], [[0, 0, 0], [1, 0, 0]], [0.0, 0.0], (2.0, 1.0))


# ----------------------------------------------------------------------------------- budget, config


def test_over_budget_raises_with_agent_count(turbine: Structure) -> None:
    cfg = PlannerConfig(flight_time_budget_s=180.0)
    with pytest.raises(PlanningError) as exc:
        plan_mission(turbine, cfg)
    msg = str(exc.value)
    assert isinstance(exc.value, UserError)
    assert "\n" not in msg and "agents would be needed" in msg and "180 s" in msg
    needed = int(msg.split(" agents would be needed")[0].split()[-1])
    assert needed > 2
    plan = plan_mission(turbine, PlannerConfig(flight_time_budget_s=180.0, auto_reassign=True))
    assert plan.config.n_agents == needed == len(plan.agents)
    assert all(a.flight_time_s <= 180.0 for a in plan.agents)
    assert any(n.startswith("re-assigned") for n in plan.notes)
    assert any("has no configured home" in n for n in plan.notes)


def test_config_errors() -> None:
    with pytest.raises(ConfigError) as exc:
        from_dict({"safety_distance_m": 25.0, "camera_max_range_m": 20.0}, PlannerConfig, source="m.toml")
    assert "safety_distance_m" in str(exc.value) and "camera_max_range_m" in str(exc.value)
    with pytest.raises(ConfigError):
        from_dict({"z_start_m": 30.0, "z_end_m": 10.0}, PlannerConfig)
    with pytest.raises(ConfigError):
        from_dict({"overlap_beta": 0.5}, PlannerConfig)
    cfg = from_dict({"homes": [[0.0, 30.0], [30.0, 0.0]], "n_agents": 2}, PlannerConfig)
    assert cfg.homes == ((0.0, 30.0), (30.0, 0.0))


def test_unsafe_home_and_empty_band(turbine: Structure) -> None:
    with pytest.raises(PlanningError, match="home of agent1"):
        plan_mission(turbine, PlannerConfig(homes=((13.0, -3.0), (27.0, 15.5))))
    with pytest.raises(PlanningError, match="no structure"):
        plan_mission(turbine, PlannerConfig(z_start_m=90.0, z_end_m=95.0))
