"""In-process batch runner: the whole closed loop, no sockets (issue 2 §3).

N trackers fly the pursuit law from their own DEKF estimates, sense every 2 s and fuse with
their neighbours over the communication graph, for S Monte-Carlo seeds at once. It calls the
same two core phases as a real-time companion (``correct`` then ``fuse_predict_control``); the
network hop is replaced by handing the stacked messages to every tracker, with the graph's
Metropolis weights. Configurations with the same number of trackers are stacked along the
seed axis, so the Python loop runs once per step for all seeds and cases of that N.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Any

import numpy as np

from estimator.core import dekf
from estimator.core.reference_path import phase_slots
from estimator.core.rotation import euler_rates, euler_to_rotation, rotation_to_euler
from estimator.core.scenario import (
    Scenario,
    VesselConfig,
    adjacency,
    initial_tracker_states,
    target_priors,
    tracker_params,
)
from estimator.core.tracker import (
    InformationMessage,
    correct,
    fuse_predict_control,
    initial_tracker_state,
)
from gcs.metrics import RunData
from vehicle_sim.core.kinematics import UnicycleLimits, unicycle_step
from vehicle_sim.core.multirotor import MultirotorParams, multirotor_step
from vehicle_sim.core.range_sensor import (
    RangeSensorParams,
    draw_sensor_epochs,
    measure_ranges,
    sensor_rngs,
)
from vehicle_sim.core.vessel import (
    ConstantVelocityVessel,
    SinusoidVessel,
    VesselSpec,
    WaypointVessel,
    vessel_states,
)

ProgressCallback = Callable[[int], None]


@dataclass(frozen=True, slots=True, kw_only=True)
class BatchConfig:
    """One configuration: a scenario (case, N, models, …) flown for ``seeds`` seeds."""

    scenario: Scenario
    seeds: int = 50
    vehicle_model: str = "unicycle"

    def __post_init__(self) -> None:
        if self.seeds < 1:
            raise ValueError("seeds must be >= 1")
        if self.vehicle_model not in ("unicycle", "multirotor"):
            raise ValueError("vehicle_model must be 'unicycle' or 'multirotor'")


def vessels_from_config(configs: Sequence[VesselConfig]) -> tuple[VesselSpec, ...]:
    """The scenario's vessel descriptions as vehicle_sim motion models."""
    out: list[VesselSpec] = []
    for v in configs:
        if v.kind == "sinusoid":
            out.append(
                SinusoidVessel(
                    offset_ned_m=v.offset_ned_m,
                    amplitude_ned_m=v.amplitude_ned_m,
                    angular_rate_rad_s=v.angular_rate_rad_s,
                    velocity_ned_mps=v.velocity_ned_mps,
                )
            )
        elif v.kind == "waypoints":
            out.append(
                WaypointVessel(
                    waypoints_ned_m=v.waypoints_ned_m, speed_mps=v.speed_mps, loop=v.loop
                )
            )
        else:
            out.append(
                ConstantVelocityVessel(
                    initial_position_ned_m=v.offset_ned_m,
                    initial_velocity_ned_mps=v.velocity_ned_mps,
                    process_noise_q_tilde=v.process_noise_q_tilde,
                )
            )
    return tuple(out)


def sensor_params(scenario: Scenario) -> RangeSensorParams:
    """The scenario's range sensor as vehicle_sim's sensor parameters."""
    s = scenario.sensor
    return RangeSensorParams(
        sigma_m=s.sigma_m,
        interval_s=s.interval_s,
        dropout_probability=s.dropout_probability,
        max_range_m=s.max_range_m,
    )


def multirotor_params(scenario: Scenario) -> MultirotorParams:
    """The scenario's multirotor limits as vehicle_sim's model parameters."""
    m = scenario.multirotor
    return MultirotorParams(
        time_constant_s=m.time_constant_s,
        max_horizontal_speed_mps=m.max_horizontal_speed_mps,
        max_vertical_speed_mps=m.max_vertical_speed_mps,
        max_acceleration_mps2=m.max_acceleration_mps2,
        max_yaw_rate_rad_s=m.max_yaw_rate_rad_s,
    )


def run_group(
    configs: Sequence[BatchConfig], progress: ProgressCallback | None = None
) -> list[RunData]:
    """Fly several configurations sharing N, target model and vehicle model in one loop.

    Row r of the stacked batch is (configuration c, seed s) with seed s ∈ 0 … S_c − 1; seed s
    draws its sensor noise with :func:`sensor_rngs` exactly as ``hullwatch-sim --seed s``.
    """
    first = configs[0].scenario
    n = first.trackers
    for c in configs:
        sc = c.scenario
        if (
            sc.trackers != n
            or sc.filter.target_model != first.filter.target_model
            or c.vehicle_model != configs[0].vehicle_model
            or sc.dt_s != first.dt_s
            or sc.steps != first.steps
            or len(sc.vessels) != len(first.vessels)
        ):
            raise ValueError("run_group needs configurations with equal N, models, dt, duration, M")
    vehicle_model = configs[0].vehicle_model
    params = tracker_params(first)
    dt = first.dt_s
    steps = first.steps
    every = first.measurement_every
    m = len(first.vessels)
    t_grid = np.arange(steps + 1, dtype=np.float64) * dt

    # Per-row truth, noise, initial states (rows = configs × seeds)
    truth_pos, truth_vel, noise, uniform, prior_mean, prior_cov = [], [], [], [], [], []
    pos0, att0, gam0 = [], [], []
    sensors: list[RangeSensorParams] = []
    row_params = []
    n_epochs = steps // every + 1
    for c in configs:
        sc = c.scenario
        specs = vessels_from_config(sc.vessels)
        p, a, g = initial_tracker_states(sc)
        pm, pc = target_priors(sc)
        for seed in range(c.seeds):
            tp, tv = vessel_states(specs, t_grid, np.random.default_rng([seed, 2]))
            truth_pos.append(tp)
            truth_vel.append(tv)
            z, u = draw_sensor_epochs(sensor_rngs(seed), n_epochs, n, m)
            noise.append(z)
            uniform.append(u)
            pos0.append(p)
            att0.append(a)
            gam0.append(g)
            prior_mean.append(pm)
            prior_cov.append(pc)
        sensors.append(sensor_params(sc))
        row_params.append(tracker_params(sc))
    rows = len(truth_pos)
    sensor = sensors[0]
    if any(s != sensor for s in sensors) or any(_params_differ(rp, params) for rp in row_params):
        raise ValueError("run_group needs identical sensor and tracker parameters")
    TP = np.stack(truth_pos)  # (R, T, M, 3)
    TV = np.stack(truth_vel)
    NOISE = np.stack(noise)  # (R, E, N, M)
    UNIF = np.stack(uniform)
    position = np.stack(pos0)  # (R, N, 3)
    rotation = euler_to_rotation(np.stack(att0))  # (R, N, 3, 3)
    velocity = np.zeros_like(position)
    yaw = np.stack(att0)[..., 2].copy()
    if vehicle_model == "multirotor":  # a copter starts level
        rotation = euler_to_rotation(np.stack([np.zeros_like(yaw), np.zeros_like(yaw), yaw], -1))
    virtual_rotation = euler_to_rotation(
        np.stack([np.zeros_like(yaw), np.zeros_like(yaw), yaw], axis=-1)
    )
    state = initial_tracker_state(
        params, np.stack(prior_mean)[:, None], np.stack(prior_cov)[:, None], np.stack(gam0)
    )

    adj = adjacency(first.graph, n)
    weights = dekf.metropolis_weights(adj)  # (N, N)
    mask = adj.astype(np.float64)  # (N, N) neighbours for eq. 11
    slot = np.broadcast_to(phase_slots(np.arange(n), n), (rows, n))
    limits = UnicycleLimits(u_min=first.unicycle.u_min, u_max=first.unicycle.u_max)
    mparams = multirotor_params(first)

    T = steps + 1
    h_pos = np.empty((rows, T, n, 3))
    h_att = np.empty((rows, T, n, 3))
    h_u = np.empty((rows, T, n, 4))
    h_est_p = np.empty((rows, T, n, m, 3))
    h_est_v = np.empty((rows, T, n, m, 3))
    h_sig = np.empty((rows, T, n, m))
    h_ref = np.empty((rows, T, n, 3))
    h_cen = np.empty((rows, T, n, 3))
    h_rad = np.empty((rows, T, n))
    h_gam = np.empty((rows, T, n))
    nan_ranges = np.full((rows, n, m), np.nan)

    for k in range(T):
        law_rotation = rotation if vehicle_model == "unicycle" else virtual_rotation
        h_pos[:, k] = position
        h_att[:, k] = rotation_to_euler(rotation)
        h_gam[:, k] = state.gamma_rad
        if k % every == 0:
            e = k // every
            ranges = measure_ranges(position, TP[:, k], NOISE[:, e], UNIF[:, e], sensor)
        else:
            ranges = nan_ranges
        state, msg = correct(params, state, ranges, position)
        stacked = InformationMessage(
            information_vector=msg.information_vector[:, None],
            information_matrix=msg.information_matrix[:, None],
        )
        state, u, _, diag = fuse_predict_control(
            params,
            state,
            weights,
            stacked,
            state.gamma_rad[:, None, :],
            state.gamma_rate_rad_s[:, None, :],
            mask,
            slot,
            position,
            law_rotation,
            float(t_grid[k]),
        )
        h_u[:, k] = u
        h_est_p[:, k] = diag.estimate_position_ned_m
        h_est_v[:, k] = diag.estimate_velocity_ned_mps
        h_sig[:, k] = diag.sigma_position_m
        h_ref[:, k] = diag.reference_point_ned_m
        h_cen[:, k] = diag.centre_ned_m
        h_rad[:, k] = diag.radius_m
        if k == T - 1:
            break
        if vehicle_model == "unicycle":
            position, rotation = unicycle_step(position, rotation, u, dt, limits)
        else:
            # Companion `velocity` profile (issue 4 §3): a virtual attitude integrated from the
            # law's (p, q, r); v_NED = R_virtual [v, 0, 0]; yaw rate = ψ̇ of the virtual attitude.
            v_sp = virtual_rotation[..., :, 0] * u[..., 0:1]
            yaw_rate = euler_rates(rotation_to_euler(virtual_rotation), u[..., 1:4])[..., 2]
            _, virtual_rotation = unicycle_step(position, virtual_rotation, u, dt, limits)
            step = multirotor_step(position, velocity, yaw, v_sp, yaw_rate, dt, mparams)
            position, velocity, yaw = step.position_ned_m, step.velocity_ned_mps, step.yaw_rad
            rotation = euler_to_rotation(np.stack([step.roll_rad, step.pitch_rad, yaw], axis=-1))
        if progress is not None and k % 50 == 0:
            progress(50)

    out: list[RunData] = []
    start = 0
    for c in configs:
        sl = slice(start, start + c.seeds)
        start += c.seeds
        sc = c.scenario
        out.append(
            RunData(
                case=sc.name,
                trackers=n,
                target_model=sc.filter.target_model,
                vehicle_model=vehicle_model,
                initial_state=sc.initial_state,
                seeds=c.seeds,
                t_s=t_grid,
                target_position_ned_m=TP[sl],
                target_velocity_ned_mps=TV[sl],
                tracker_position_ned_m=h_pos[sl],
                tracker_attitude_rad=h_att[sl],
                control_u=h_u[sl],
                estimate_position_ned_m=h_est_p[sl],
                estimate_velocity_ned_mps=h_est_v[sl],
                sigma_position_m=h_sig[sl],
                reference_point_ned_m=h_ref[sl],
                centre_ned_m=h_cen[sl],
                radius_m=h_rad[sl],
                gamma_rad=h_gam[sl],
                slot_rad=np.broadcast_to(slot[:1], (c.seeds, n))[:, None, :]
                .repeat(T, axis=1)
                .copy(),
                u_min=np.asarray(sc.unicycle.u_min, dtype=np.float64),
                u_max=np.asarray(sc.unicycle.u_max, dtype=np.float64),
            )
        )
    return out


_SCALAR_PARAMS = ("dt_s", "range_sigma_m", "q_tilde", "k_c", "k_gamma", "omega_bar_rad_s",
                  "alpha_m", "r_z_m", "gamma_dynamics", "centre_method", "convergence_sigma_m")  # fmt: skip
_ARRAY_PARAMS = ("epsilon_body_m", "k_p", "u_min", "u_max")


def _params_differ(a: object, b: object) -> bool:
    if any(getattr(a, name) != getattr(b, name) for name in _SCALAR_PARAMS):
        return True
    return any(not np.array_equal(getattr(a, n), getattr(b, n)) for n in _ARRAY_PARAMS)


def group_key(config: BatchConfig) -> tuple[object, ...]:
    """Configurations with equal keys share one stacked loop (cases, seeds, initial states and
    priors may differ per row; everything the step functions see as parameters may not)."""
    sc = config.scenario
    f = sc.filter
    return (
        sc.trackers,
        config.vehicle_model,
        sc.dt_s,
        sc.steps,
        len(sc.vessels),
        (f.target_model, f.q_tilde, f.convergence_sigma_m, f.prior_variance_ned),
        sc.sensor,
        sc.control,
        sc.unicycle,
        sc.multirotor,
        sc.graph,
    )


def run_batch(
    configs: Sequence[BatchConfig],
    progress: ProgressCallback | None = None,
    workers: int = 1,
) -> tuple[list[RunData], float]:
    """Run every configuration; returns the runs in input order and the simulation's wall time.

    Configurations are grouped by :func:`group_key` and each group is one stacked loop; with
    ``workers > 1`` the groups run in that many processes (largest first), reporting progress
    through a queue. Results do not depend on ``workers``.
    """
    t0 = time.perf_counter()
    groups: dict[tuple[object, ...], list[int]] = {}
    for i, c in enumerate(configs):
        groups.setdefault(group_key(c), []).append(i)
    order = sorted(groups.values(), key=lambda idx: -_group_cost([configs[i] for i in idx]))
    results: list[RunData | None] = [None] * len(configs)
    if workers <= 1 or len(order) == 1:
        for indices in order:
            runs = run_group([configs[i] for i in indices], progress)
            for i, run in zip(indices, runs, strict=True):
                results[i] = run
    else:
        ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None
        with mp.Manager() as manager:
            queue = manager.Queue()
            with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
                futures = {
                    pool.submit(_group_worker, [configs[i] for i in idx], queue): idx
                    for idx in order
                }
                pending = set(futures)
                while pending:
                    done, pending = wait(pending, timeout=0.1)
                    _drain(queue, progress)
                    for fut in done:
                        for i, run in zip(futures[fut], fut.result(), strict=True):
                            results[i] = run
                _drain(queue, progress)
    wall = time.perf_counter() - t0
    return [r for r in results if r is not None], wall


def _group_cost(configs: Sequence[BatchConfig]) -> float:
    """Rough relative cost of a group: the per-step overhead plus the filter pairs."""
    rows = sum(c.seeds for c in configs)
    sc = configs[0].scenario
    return sc.steps * (1.0 + rows * sc.trackers * len(sc.vessels) / 300.0)


def _group_worker(configs: list[BatchConfig], queue: Any) -> list[RunData]:
    return run_group(configs, queue.put)


def _drain(queue: Any, progress: ProgressCallback | None) -> None:
    while True:
        try:
            units = queue.get_nowait()
        except Exception:  # queue.Empty from the manager proxy
            return
        if progress is not None:
            progress(int(units))


def total_progress_units(configs: Sequence[BatchConfig]) -> int:
    """Progress units reported by :func:`run_batch` (50 steps per unit call, per group)."""
    groups = {group_key(c): c for c in configs}
    return sum((c.scenario.steps // 50) * 50 for c in groups.values())
