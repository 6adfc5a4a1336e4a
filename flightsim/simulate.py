"""The closed loop: planner → MPC → attitude loop → hexacopter (+ wind) → IMU/UWB → error-state EKF → MPC.

One plain loop over the IMU ticks (100 Hz). The position controller and the attitude loop fly on the
estimator's output only (estimated pose, gyro minus estimated bias); ground truth is used only to drive the
plant and sensors and to score. Each agent has its own stack and its own random stream (spawned from the
mission seed), so a seed reproduces a mission bit for bit and adding an agent does not change the others.

Units SI; site frame z up; body FLU.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from aerial_common.errors import UserError
from aerial_common.frames import rot_z, yaw_of
from flightsim.estimation.config import with_imu_noise
from flightsim.estimation.eskf import Eskf
from flightsim.interfaces import AttitudeCommand, BodyState, LogSink, NavEstimate, NullSink, WindField
from flightsim.mission import MissionConfig
from flightsim.planning.planner import AgentPlan, MissionPlan, plan_mission
from flightsim.planning.trajectory import TrajectorySamples
from flightsim.sensors.baro import Barometer
from flightsim.sensors.gnss import GnssReceiver
from flightsim.sensors.imu import Imu
from flightsim.sensors.uwb import UwbRanging
from flightsim.vehicle.attitude import AttitudeController
from flightsim.vehicle.hexacopter import Hexacopter
from flightsim.vehicle.mpc import LinearMpc
from flightsim.world.structure import Structure, build_turbine
from flightsim.world.wind import make_wind

F64 = NDArray[np.float64]

LAND_SPEED_MPS = 0.3  # descent after the reference's end until touch-down is detected
LAND_TIMEOUT_S = 20.0  # disarm anyway this long after the reference ended

# A frame hook receives (agent, t, true state, estimate) at the camera rate; the camera/log layer plugs in.

FrameHook = Callable[[str, float, BodyState, NavEstimate], None]
# A frame gate says, from (agent, reference time), whether a frame is wanted now (e.g. only during holds).
FrameGate = Callable[[str, float], bool]


@dataclass
class Track:
    """Time series of one agent at the record rate (arrays built at the end)."""

    t: list[float] = field(default_factory=list)
    truth: list[F64] = field(default_factory=list)
    estimate: list[F64] = field(default_factory=list)
    reference: list[F64] = field(default_factory=list)
    yaw_truth: list[float] = field(default_factory=list)
    yaw_reference: list[float] = field(default_factory=list)
    sigma_position: list[F64] = field(default_factory=list)
    phase: list[str] = field(default_factory=list)  # "ground" | segment label of the plan

    def arrays(self) -> dict[str, NDArray]:
        return {
            "t": np.asarray(self.t),
            "truth": np.asarray(self.truth),
            "estimate": np.asarray(self.estimate),
            "reference": np.asarray(self.reference),
            "yaw_truth": np.asarray(self.yaw_truth),
            "yaw_reference": np.asarray(self.yaw_reference),
            "sigma_position": np.asarray(self.sigma_position),
            "phase": np.asarray(self.phase),
        }


@dataclass
class AgentRun:
    name: str
    plan: AgentPlan
    plant: Hexacopter
    attitude: AttitudeController
    mpc: LinearMpc
    imu: Imu
    uwb: UwbRanging
    ekf: Eskf
    wind: WindField  # each agent's own turbulence stream (one Dryden series per vehicle)
    baro: Barometer | None = None
    gnss: GnssReceiver | None = None
    t_start: float | None = None  # sim time the reference starts (armed)
    finished: bool = False
    rotor_cmd: F64 = field(default_factory=lambda: np.zeros(6))
    command: AttitudeCommand | None = None
    track: Track = field(default_factory=Track)
    nlos_ranges: int = 0
    ranges: int = 0


@dataclass
class SimulationResult:
    config: MissionConfig
    structure: Structure
    plan: MissionPlan
    agents: list[AgentRun]
    sim_time_s: float
    wall_time_s: float  # the loop only (not planning and set-up)
    cpu_time_s: float = float("nan")  # this process's CPU time over the loop: steadier on a shared machine

    @property
    def real_time_factor(self) -> float:
        return self.sim_time_s / max(self.wall_time_s, 1e-9)

    @property
    def cpu_real_time_factor(self) -> float:
        """Simulated seconds per CPU second of the loop: the real-time factor the loop would have alone on
        its core (wall time on a loaded machine also counts the other processes' turns)."""
        return self.sim_time_s / max(self.cpu_time_s, 1e-9)


def _initial_state(plan: AgentPlan) -> BodyState:
    first = plan.reference.sample(0.0)
    state = BodyState(t=0.0)
    state.position_m = np.array([first.position_m[0], first.position_m[1], 0.0])
    state.world_from_body = rot_z(first.yaw_rad)
    return state


class MissionCheckError(UserError):
    """The planned mission cannot be flown safely as configured (e.g. too few UWB anchors in reach)."""


def check_anchor_reach(
    cfg: MissionConfig, structure: Structure, plan: MissionPlan, rate_hz: float = 1.0
) -> None:
    """Every planned airborne position must have `sim.min_anchors_in_reach` anchors in range and in line of
    sight: with fewer the UWB fix is underdetermined (the paper: one anchor is often hidden by the tower)."""
    uwb = UwbRanging(
        cfg.uwb, np.random.default_rng(0), scene=structure.raycasting_scene if cfg.sim.nlos else None
    )
    need = cfg.sim.min_anchors_in_reach
    for a in plan.agents:
        ts = np.arange(0.0, a.reference.duration_s, 1.0 / rate_hz)
        pos = a.reference.sample_many(ts).position_m
        for t, p in zip(ts, pos):
            if p[2] < 1.0:
                continue
            n = uwb.anchors_in_reach(p)
            if n < need:
                raise MissionCheckError(
                    f"{a.name} would have only {n} UWB anchor(s) in reach at t = {t:.0f} s, position "
                    f"({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) m (need {need}): add or move anchors, or raise "
                    f"uwb.max_range_m = {cfg.uwb.max_range_m:g}"
                )


def build_agents(cfg: MissionConfig, structure: Structure, plan: MissionPlan) -> list[AgentRun]:
    root = np.random.default_rng(cfg.seed)
    streams = root.spawn(len(plan.agents))
    scene = structure.raycasting_scene if cfg.sim.nlos else None
    agents = []
    for agent_plan, rng in zip(plan.agents, streams):
        imu_rng, uwb_rng, wind_rng, baro_rng = rng.spawn(4)
        # The receiver's stream is spawned after the others, so a mission without GNSS flies as before.
        gnss = GnssReceiver(cfg.gnss, rng.spawn(1)[0], scene=scene) if cfg.gnss.enabled else None
        initial = _initial_state(agent_plan)
        yaw0 = yaw_of(initial.world_from_body)
        agents.append(
            AgentRun(
                name=agent_plan.name,
                plan=agent_plan,
                plant=Hexacopter(cfg.vehicle, initial),
                attitude=AttitudeController(cfg.attitude, cfg.vehicle),
                mpc=LinearMpc(
                    cfg.mpc,
                    cfg.vehicle.total_mass_kg,
                    cfg.vehicle.gravity_mps2,
                    max_thrust_n=cfg.vehicle.max_thrust_n,
                ),
                imu=Imu(cfg.imu, imu_rng),
                uwb=UwbRanging(cfg.uwb, uwb_rng, scene=scene),
                wind=make_wind(cfg.wind, wind_rng),
                baro=Barometer(cfg.baro, baro_rng, initial.position_m[2]) if cfg.baro.enabled else None,
                gnss=gnss,
                ekf=Eskf(
                    with_imu_noise(cfg.estimator, cfg.imu), cfg.uwb.anchors_array_m, initial_yaw_rad=yaw0
                ),
            )
        )
    return agents


class _ShiftedReference:
    """The plan's reference on the simulation clock (it starts when the agent is armed). After its end the
    reference keeps descending at `land_speed_mps` below the pad, as an autopilot's landing does, so the
    vehicle touches down whatever small height offset its estimate has; touch-down then disarms it.

    With `grid_s` (the loop's tick) a `SmoothTrajectory`-like reference is tabulated once on that grid:
    the controller samples its horizon at loop ticks plus multiples of its prediction step, which are grid
    points, so `sample_many` gathers rows instead of evaluating the piecewise polynomial at every control
    step. Times off the grid (by more than 1 ns) are evaluated as before."""

    def __init__(self, reference, t0: float, land_speed_mps: float, grid_s: float | None = None) -> None:
        self._ref = reference
        self._t0 = t0
        self._v = land_speed_mps
        self._table: F64 | None = None
        if grid_s is not None and hasattr(reference, "sample_many"):
            self._tabulate(float(grid_s))

    def _tabulate(self, grid_s: float) -> None:
        duration = float(self._ref.duration_s)
        ts = np.arange(int(duration / grid_s) + 2) * grid_s
        ts = ts[ts <= duration]
        # One extra row after the end: the reference clamps its position there and is at rest.
        many = self._ref.sample_many(np.append(ts, duration + 1.0))
        if not isinstance(many, TrajectorySamples):
            return
        self._grid_s, self._inv_grid, self._n_grid = grid_s, 1.0 / grid_s, len(ts)
        self._table = np.column_stack(
            [many.position_m, many.velocity_mps, many.acceleration_mps2, many.yaw_rad, many.yaw_rate_radps]
        )

    def _lookup(self, tau: F64) -> TrajectorySamples | None:
        j = np.rint(tau * self._inv_grid)
        if tau.size == 0 or j.min() < 0.0 or np.abs(tau - j * self._grid_s).max() > 1e-9:
            return None
        rows = self._table[np.minimum(j, self._n_grid).astype(np.intp)]
        return TrajectorySamples(tau, rows[:, 0:3], rows[:, 3:6], rows[:, 6:9], rows[:, 9], rows[:, 10])

    @property
    def duration_s(self) -> float:
        return self._ref.duration_s

    def sample(self, t: float):
        p = self._ref.sample(t - self._t0)
        over = t - self._t0 - self._ref.duration_s
        if over <= 0.0:
            return p
        pos = p.position_m.copy()
        pos[2] -= self._v * over
        return dataclasses.replace(p, position_m=pos, velocity_mps=np.array([0.0, 0.0, -self._v]))

    def sample_many(self, ts):
        tau = np.asarray(ts, dtype=float) - self._t0
        many = self._lookup(tau) if self._table is not None else None
        if many is None:
            many = self._ref.sample_many(tau)
        if tau.size == 0 or tau.max() <= self._ref.duration_s:
            return many
        over = tau - self._ref.duration_s
        after = over > 0.0
        pos, vel = many.position_m.copy(), many.velocity_mps.copy()
        pos[after, 2] -= self._v * over[after]
        vel[after] = (0.0, 0.0, -self._v)
        return dataclasses.replace(many, position_m=pos, velocity_mps=vel)


def simulate(
    cfg: MissionConfig,
    *,
    sink: LogSink | None = None,
    frame_hook: FrameHook | None = None,
    frame_rate_hz: float = 0.0,
    progress: Callable[[float, float], None] | None = None,
    structure: Structure | None = None,
    plan: MissionPlan | None = None,
    max_sim_s: float | None = None,
    frame_gate: FrameGate | None = None,
) -> SimulationResult:
    """Fly the whole mission in closed loop. `sink` receives every sensor sample, estimate and true state;
    `frame_hook` is called at `frame_rate_hz` while an agent flies (and `frame_gate`, if given, agrees)."""
    sink = sink or NullSink()
    structure = structure or build_turbine(cfg.structure)
    plan = plan or plan_mission(structure, cfg.planner)
    check_anchor_reach(cfg, structure, plan)
    agents = build_agents(cfg, structure, plan)

    dt = cfg.imu.dt_s
    record_every = max(int(round(1.0 / (cfg.sim.record_rate_hz * dt))), 1)
    frame_every = max(int(round(1.0 / (frame_rate_hz * dt))), 1) if frame_rate_hz > 0 and frame_hook else 0
    longest = max(a.plan.reference.duration_s for a in agents)
    t_end_budget = cfg.sim.ground_init_s + longest + LAND_TIMEOUT_S + 60.0  # EKF init may delay arming
    refs: dict[str, _ShiftedReference] = {}

    wall0 = time.perf_counter()
    cpu0 = time.process_time()
    k = 0
    t = 0.0
    while True:
        t = k * dt
        for a in agents:
            if a.finished:
                continue  # landed and disarmed: its log ends here
            state = a.plant.state
            imu = a.imu.measure(state)
            a.ekf.propagate(imu)
            sink.imu(a.name, imu)
            for meas in a.uwb.measure(t, state.position_m):
                a.ranges += 1
                a.nlos_ranges += int(meas.nlos)
                a.ekf.update_range(meas)
                sink.uwb_range(a.name, meas)
            if a.baro is not None and (height := a.baro.measure(state)) is not None:
                a.ekf.update_height(height)
            if a.gnss is not None and (fix := a.gnss.measure(t, state.position_m)) is not None:
                sink.gnss_fix(a.name, fix)  # logged for the offline smoother; the onboard filter flies on UWB

            if not a.ekf.is_initialised:
                a.rotor_cmd = np.zeros(6)
            else:
                est = a.ekf.estimate()
                if a.t_start is None and t >= cfg.sim.ground_init_s:
                    a.t_start = t
                    refs[a.name] = _ShiftedReference(a.plan.reference, t, LAND_SPEED_MPS, grid_s=dt)
                if a.t_start is not None and not a.finished:
                    ref = refs[a.name]
                    a.command = a.mpc.update(t, est, ref)
                    gyro = imu.gyro_radps - est.gyro_bias_radps
                    a.rotor_cmd = a.attitude.update(a.command, est.world_from_body, gyro)
                    if t - a.t_start > ref.duration_s and (
                        a.plant.on_ground or t - a.t_start > ref.duration_s + LAND_TIMEOUT_S
                    ):
                        a.finished = True  # touch-down detected at the end of the reference: disarm
                        a.rotor_cmd = np.zeros(6)
                else:
                    a.rotor_cmd = np.zeros(6)
                if not a.finished:
                    sink.estimate(a.name, est)
                if k % record_every == 0:
                    _record(a, t, state, est)
                if (
                    frame_every
                    and k % frame_every == 0
                    and a.t_start is not None
                    and not a.finished
                    and (frame_gate is None or frame_gate(a.name, t - a.t_start))
                ):
                    frame_hook(a.name, t, state, est)
            sink.truth(a.name, state)

        for a in agents:
            if not a.finished:
                a.plant.step(dt, a.rotor_cmd, a.wind.velocity(t, a.plant.state.position_m))
        k += 1
        if progress and k % 100 == 0:
            progress(t, cfg.sim.ground_init_s + longest)
        if all(a.finished for a in agents):
            break
        if t > t_end_budget or (max_sim_s is not None and t >= max_sim_s):
            break
    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    for a in agents:
        _record_reference(a, refs.get(a.name))
    return SimulationResult(cfg, structure, plan, agents, sim_time_s=t, wall_time_s=wall, cpu_time_s=cpu)


def _record(a: AgentRun, t: float, state: BodyState, est: NavEstimate) -> None:
    tr = a.track
    tr.t.append(t)
    tr.truth.append(state.position_m.copy())
    tr.estimate.append(est.position_m.copy())
    tr.yaw_truth.append(yaw_of(state.world_from_body))
    tr.sigma_position.append(np.sqrt(np.diag(est.covariance)[:3]))


def _record_reference(a: AgentRun, ref: _ShiftedReference | None) -> None:
    """The reference and phase at the recorded times, vectorised once the flight is over (sampling them
    point by point inside the loop cost a few per cent of it)."""
    tr = a.track
    ts = np.asarray(tr.t, dtype=float)
    flying = np.zeros(len(ts), dtype=bool) if ref is None or a.t_start is None else ts >= a.t_start
    pos = np.full((len(ts), 3), np.nan)
    yaw = np.full(len(ts), np.nan)
    phase = np.full(len(ts), "ground", dtype=object)
    if flying.any():
        if hasattr(ref, "sample_many"):
            many = ref.sample_many(ts[flying])
            pos[flying], yaw[flying] = many.position_m, many.yaw_rad
        else:  # the Reference protocol promises only sample(t)
            points = [ref.sample(float(t)) for t in ts[flying]]
            pos[flying] = [p.position_m for p in points]
            yaw[flying] = [p.yaw_rad for p in points]
        phase[flying] = a.plan.label_at(ts[flying] - a.t_start)
    tr.reference = list(pos)
    tr.yaw_reference = yaw.tolist()
    tr.phase = [str(p) for p in phase]
