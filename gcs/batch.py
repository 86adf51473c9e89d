"""In-process batch runner: the whole closed loop, no sockets.

N trackers fly the pursuit law from their own DEKF estimates, sense every 2 s and fuse with
their neighbours over the communication graph, for S Monte-Carlo seeds at once. It calls the
same two core phases as a real-time companion (``correct`` then ``fuse_predict_control``); the
network hop is replaced by handing the stacked messages to every tracker, with the graph's
Metropolis weights. Configurations with the same number of trackers are stacked along the
seed axis, so the Python loop runs once per step for all seeds and cases of that N.
"""

from __future__ import annotations

import itertools
import mmap
import multiprocessing as mp
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from estimator.core import compiled, dekf
from estimator.core.consistency import nees
from estimator.core.initialiser import (
    InitialiserParams,
    RangeWindow,
    empty_window,
    initialise_tracker,
    search_circle_state,
)
from estimator.core.reference_path import phase_slots
from estimator.core.rotation import euler_rates, euler_to_rotation, rotation_to_euler
from estimator.core.scenario import (
    Scenario,
    VesselConfig,
    adjacency,
    initial_tracker_states,
    initialiser_params,
    measurement_scale,
    search_radius_flown_m,
    target_priors,
    tracker_params,
)
from estimator.core.tracker import (
    InformationMessage,
    TrackerState,
    correct_with_check,
    fuse_predict_control,
    initial_tracker_state,
)
from estimator.core.types import FloatArray
from gcs.bounds_report import with_bounds
from gcs.metrics import RunData
from vehicle_sim.core.kinematics import UnicycleLimits, unicycle_step
from vehicle_sim.core.multirotor import MultirotorParams, multirotor_step
from vehicle_sim.core.range_sensor import (
    RangeSensorParams,
    draw_outlier_epochs,
    draw_sensor_epochs,
    measure_ranges,
    outlier_rng,
    sensor_rngs,
)
from vehicle_sim.core.vessel import VesselSpec, vessel_states
from vehicle_sim.core.world import vessel_from_config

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
    """The scenario's vessel descriptions as vehicle_sim motion models (as the simulator)."""
    return tuple(vessel_from_config(v) for v in configs)


def sensor_params(scenario: Scenario) -> RangeSensorParams:
    """The scenario's range sensor as vehicle_sim's sensor parameters."""
    s = scenario.sensor
    return RangeSensorParams(
        sigma_m=s.sigma_m,
        interval_s=s.interval_s,
        dropout_probability=s.dropout_probability,
        max_range_m=s.max_range_m,
        outlier_probability=s.outlier_probability,
        outlier_min_m=s.outlier_min_m,
        outlier_max_m=s.outlier_max_m,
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


@dataclass(frozen=True, slots=True)
class _Plan:
    """A set of (configuration, seed) rows flattened onto one agent axis (row-major)."""

    configs: tuple[BatchConfig, ...]
    rows: tuple[tuple[int, int], ...]  # (config index, seed)


def run_group(
    configs: Sequence[BatchConfig], progress: ProgressCallback | None = None
) -> list[RunData]:
    """Fly several configurations that share the step functions' parameters in one loop.

    Every (configuration, seed) row contributes its N trackers to one flat *agent* axis; each
    agent fuses its own message with those of its neighbours in its own row (a padded neighbour
    table of width K = 1 + max degree), exactly as a companion receives them. Rows may differ in
    case, N, graph, initial state and priors. Seed s draws its sensor noise with
    :func:`sensor_rngs` exactly as ``hullwatch-sim --seed s``.
    """
    key = _merge_key(configs[0])
    if any(_merge_key(c) != key for c in configs):
        raise ValueError("run_group needs configurations with equal models, dt, duration, M")
    rows = tuple((ci, seed) for ci, c in enumerate(configs) for seed in range(c.seeds))
    return _split_runs(_Plan(configs=tuple(configs), rows=rows), _fly(configs, rows, progress))


def _history_shapes(n_agents: int, n_rows: int, T: int, m: int) -> dict[str, tuple[int, ...]]:
    """Shapes of the histories: time-major (T, A, …), so each step writes contiguous memory."""
    return {
        "pos": (T, n_agents, 3),
        "att": (T, n_agents, 3),
        "u": (T, n_agents, 4),
        "est_p": (T, n_agents, m, 3),
        "est_v": (T, n_agents, m, 3),
        "sig": (T, n_agents, m),
        "ref": (T, n_agents, 3),
        "cen": (T, n_agents, 3),
        "rad": (T, n_agents),
        "gam": (T, n_agents),
        "nees_p": (T, n_agents, m),
        "nees_x": (T, n_agents, m),
        "nis": (T, n_agents, m),
        "rw": (T, n_agents, m),
        "rng": (T, n_agents, m),
        "truth_p": (n_rows, T, m, 3),
        "truth_v": (n_rows, T, m, 3),
    }


def _fly(
    configs: Sequence[BatchConfig],
    rows: Sequence[tuple[int, int]],
    progress: ProgressCallback | None,
    out: dict[str, FloatArray] | None = None,
    agent_offset: int = 0,
    row_offset: int = 0,
) -> dict[str, FloatArray]:
    """The closed loop over the agents of ``rows``.

    Writes the histories into ``out`` (time-major (T, A, …), agents from ``agent_offset``; the
    rows' truth (R, T, M, 3) from ``row_offset``), allocating it when None, and returns it."""
    first = configs[0].scenario
    vehicle_model = configs[0].vehicle_model
    params = tracker_params(first)
    dt, steps, every = first.dt_s, first.steps, first.measurement_every
    m = len(first.vessels)
    t_grid = np.arange(steps + 1, dtype=np.float64) * dt
    n_epochs = steps // every + 1
    sensor = sensor_params(first)

    # Per-row world and per-agent initial state, neighbour table, weights and slots.
    per_config = []
    for c in configs:
        sc = c.scenario
        adj = adjacency(sc.graph, sc.trackers)
        per_config.append(
            (
                vessels_from_config(sc.vessels),
                initial_tracker_states(sc),
                target_priors(sc),
                adj,
                dekf.metropolis_weights(adj),
                phase_slots(np.arange(sc.trackers), sc.trackers),
            )
        )
    k_width = 1 + max(int(pc[3].sum(axis=1).max(initial=0)) for pc in per_config)
    truth_pos: list[FloatArray] = []
    truth_vel: list[FloatArray] = []
    agent_row: list[int] = []
    noise: list[FloatArray] = []
    uniform: list[FloatArray] = []
    outliers: list[FloatArray] = []
    pos0: list[FloatArray] = []
    att0: list[FloatArray] = []
    gam0: list[float] = []
    pmean: list[FloatArray] = []
    pcov: list[FloatArray] = []
    slots: list[float] = []
    nbr_idx: list[list[int]] = []
    nbr_w: list[list[float]] = []
    nbr_mask: list[list[float]] = []
    for r, (ci, seed) in enumerate(rows):
        specs, (p, a, g), (pm, pc), adj, weights, slot = per_config[ci]
        n = configs[ci].scenario.trackers
        tp, tv = vessel_states(specs, t_grid, np.random.default_rng([seed, 2]))
        truth_pos.append(tp)
        truth_vel.append(tv)
        z, u = draw_sensor_epochs(sensor_rngs(seed), n_epochs, n, m)  # (E, N, M)
        o = draw_outlier_epochs(outlier_rng(seed), n_epochs, n, m)  # (E, N, M, 2)
        base = len(agent_row)
        for i in range(n):
            agent_row.append(r)
            noise.append(z[:, i])
            uniform.append(u[:, i])
            outliers.append(o[:, i])
            pos0.append(p[i])
            att0.append(a[i])
            gam0.append(g[i])
            pmean.append(pm)
            pcov.append(pc)
            slots.append(slot[i])
            peers = [int(j) for j in np.flatnonzero(adj[i])]
            idx = [base + i] + [base + j for j in peers]
            w = [weights[i, i]] + [weights[i, j] for j in peers]
            mask = [0.0] + [1.0] * len(peers)
            pad = k_width - len(idx)
            nbr_idx.append(idx + [base + i] * pad)
            nbr_w.append(w + [0.0] * pad)
            nbr_mask.append(mask + [0.0] * pad)
    TP = np.stack(truth_pos)  # (R, T, M, 3)
    row_of = np.asarray(agent_row)
    NOISE = np.stack(noise)[:, :, None, :]  # (A, E, 1, M)
    UNIF = np.stack(uniform)[:, :, None, :]
    OUTL = np.stack(outliers)[:, :, None, :, :]  # (A, E, 1, M, 2)
    TV = np.stack(truth_vel)  # (R, T, M, 3)
    idx_a = np.asarray(nbr_idx)  # (A, K)
    w_a = np.asarray(nbr_w)
    mask_a = np.asarray(nbr_mask)
    slot_a = np.asarray(slots)
    # ω per agent (hybrid fusion: its configuration's N), broadcast over the targets
    scale_a = np.asarray([measurement_scale(configs[rows[r][0]].scenario) for r in agent_row])
    scale_a = scale_a[:, None]
    position = np.stack(pos0)  # (A, 3)
    att = np.stack(att0)
    yaw = att[:, 2].copy()
    level = euler_to_rotation(np.stack([np.zeros_like(yaw), np.zeros_like(yaw), yaw], -1))
    rotation = euler_to_rotation(att) if vehicle_model == "unicycle" else level.copy()
    virtual_rotation = level
    velocity = np.zeros_like(position)
    state = initial_tracker_state(params, np.stack(pmean), np.stack(pcov), np.asarray(gam0))
    init, window, state = _search_start(first, state, len(agent_row), m)
    limits = UnicycleLimits(u_min=first.unicycle.u_min, u_max=first.unicycle.u_max)
    mparams = multirotor_params(first)

    n_agents, T = len(agent_row), steps + 1
    if out is None:
        out = {k: np.empty(v) for k, v in _history_shapes(n_agents, len(rows), T, m).items()}
    mine = slice(agent_offset, agent_offset + n_agents)
    h = {name: arr[:, mine] for name, arr in out.items() if not name.startswith("truth")}
    nan_ranges = np.full((n_agents, m), np.nan)
    for k in range(T):
        law_rotation = rotation if vehicle_model == "unicycle" else virtual_rotation
        h["pos"][k] = position
        h["att"][k] = rotation_to_euler(rotation)
        h["gam"][k] = state.gamma_rad
        truth_p = TP[row_of, k]  # (A, M, 3): each agent's row's vessels at step k
        if k % every == 0:
            e = k // every
            ranges = measure_ranges(
                position[:, None, :], truth_p, NOISE[:, e], UNIF[:, e], sensor, OUTL[:, e]
            )[:, 0]
        else:
            ranges = nan_ranges
        h["rng"][k] = ranges  # for the bounds replay (gcs.bounds_report): every range measured
        if init is not None and window is not None and k % every == 0:
            window, state, ranges, _ = initialise_tracker(
                params.model, init, window, state, ranges, position, float(t_grid[k])
            )
        state, msg, check = correct_with_check(params, state, ranges, position, scale_a)
        h["nis"][k] = check.nis
        h["rw"][k] = np.where(check.present, check.weight, np.nan)
        # The network hop: every agent receives its own and its neighbours' step-k messages.
        received = InformationMessage(
            information_vector=msg.information_vector[idx_a],
            information_matrix=msg.information_matrix[idx_a],
        )
        state, u, _, diag = fuse_predict_control(
            params,
            state,
            w_a,
            received,
            state.gamma_rad[idx_a],
            state.gamma_rate_rad_s[idx_a],
            mask_a,
            slot_a,
            position,
            law_rotation,
            float(t_grid[k]),
        )
        h["u"][k] = u
        h["est_p"][k] = diag.estimate_position_ned_m
        h["est_v"][k] = diag.estimate_velocity_ned_mps
        h["sig"][k] = diag.sigma_position_m
        h["ref"][k] = diag.reference_point_ned_m
        h["cen"][k] = diag.centre_ned_m
        h["rad"][k] = diag.radius_m
        h["nees_p"][k], h["nees_x"][k] = nees(
            params.model,
            diag.estimate_mean,
            diag.estimate_covariance,
            truth_p,
            TV[row_of, k],
            diag.estimate_information_matrix,
        )
        if k == T - 1:
            break
        if vehicle_model == "unicycle":
            position, rotation = unicycle_step(position, rotation, u, dt, limits)
        else:
            # Companion `velocity` profile: a virtual attitude integrated from the
            # law's (p, q, r); v_NED = R_virtual [v, 0, 0]; yaw rate = ψ̇ of the virtual attitude.
            v_sp = virtual_rotation[..., :, 0] * u[..., 0:1]
            yaw_rate = euler_rates(rotation_to_euler(virtual_rotation), u[..., 1:4])[..., 2]
            _, virtual_rotation = unicycle_step(position, virtual_rotation, u, dt, limits)
            step = multirotor_step(position, velocity, yaw, v_sp, yaw_rate, dt, mparams)
            position, velocity, yaw = step.position_ned_m, step.velocity_ned_mps, step.yaw_rad
            rotation = euler_to_rotation(np.stack([step.roll_rad, step.pitch_rad, yaw], axis=-1))
        if progress is not None and k % 50 == 0:
            progress(50 * len(rows))
    out["truth_p"][row_offset : row_offset + len(rows)] = TP
    out["truth_v"][row_offset : row_offset + len(rows)] = TV
    return out


def _search_start(
    scenario: Scenario, state: TrackerState, n_agents: int, m: int
) -> tuple[InitialiserParams | None, RangeWindow | None, TrackerState]:
    """With ``filter.prior = "none"``: the initialiser, empty range windows and the search circle
    held (the companion does the same per tracker); otherwise (None, None, state)."""
    init = initialiser_params(scenario)
    if init is None:
        return None, None, state
    held = search_circle_state(state, init.search_centre_ne_m, search_radius_flown_m(scenario))
    return init, empty_window((n_agents,), init.window_epochs, m), held


def _split_runs(plan: _Plan, h: dict[str, FloatArray]) -> list[RunData]:
    """Cut the time-major histories back into one RunData (S, T, N, …) per configuration."""
    out: list[RunData] = []
    row0 = agent0 = 0
    first = plan.configs[0].scenario
    T = first.steps + 1
    t_grid = np.arange(T, dtype=np.float64) * first.dt_s
    for c in plan.configs:
        sc = c.scenario
        n, s = sc.trackers, c.seeds
        a = slice(agent0, agent0 + s * n)
        r = slice(row0, row0 + s)
        agent0 += s * n
        row0 += s

        def cut(name: str, a: slice = a, n: int = n, s: int = s) -> FloatArray:
            # (T, S·N, …) → (S, T, N, …) as a view: no copy of the histories (hundreds of MB)
            arr = h[name][:, a]
            return np.swapaxes(arr.reshape(T, s, n, *arr.shape[2:]), 0, 1)

        slot = phase_slots(np.arange(n), n)
        out.append(
            RunData(
                case=sc.name,
                trackers=n,
                target_model=sc.filter.target_model,
                vehicle_model=c.vehicle_model,
                initial_state=sc.initial_state,
                seeds=s,
                t_s=t_grid,
                target_position_ned_m=h["truth_p"][r],
                target_velocity_ned_mps=h["truth_v"][r],
                tracker_position_ned_m=cut("pos"),
                tracker_attitude_rad=cut("att"),
                control_u=cut("u"),
                estimate_position_ned_m=cut("est_p"),
                estimate_velocity_ned_mps=cut("est_v"),
                sigma_position_m=cut("sig"),
                reference_point_ned_m=cut("ref"),
                centre_ned_m=cut("cen"),
                radius_m=cut("rad"),
                gamma_rad=cut("gam"),
                slot_rad=np.broadcast_to(slot, (s, T, n)).copy(),
                u_min=np.asarray(sc.unicycle.u_min, dtype=np.float64),
                u_max=np.asarray(sc.unicycle.u_max, dtype=np.float64),
                nees_position=cut("nees_p"),
                nees_state=cut("nees_x"),
                nis=cut("nis"),
                range_weight=cut("rw"),
                range_m=cut("rng"),
                label=_config_label(sc),
            )
        )
    return out


def _config_label(sc: Scenario) -> str:
    """The non-default estimation options of a scenario, for labels ("" when none)."""
    parts = []
    if sc.control.margin_sigma_gain > 0:
        parts.append(f"kappa{sc.control.margin_sigma_gain:g}")
    if sc.control.feasible_omega:
        parts.append("feasible")
    if sc.sensor.outlier_probability > 0:
        parts.append(f"outliers{sc.sensor.outlier_probability:g}")
    if sc.filter.robust != "none":
        parts.append(sc.filter.robust)
    if sc.filter.fusion != "paper":
        parts.append(sc.filter.fusion)
    if sc.filter.iterations > 1:
        parts.append(f"iekf{sc.filter.iterations}")
    if sc.filter.q_tilde != 0.05**2:
        parts.append(f"q{sc.filter.q_tilde:g}")
    if sc.filter.prior == "none":
        parts.append("noprior")
    return "-".join(parts)


def _merge_key(config: BatchConfig) -> tuple[object, ...]:
    """Configurations with equal keys share one loop: cases, N, graphs, seeds, initial states
    and priors may differ per row; what the step functions take as parameters may not."""
    sc = config.scenario
    f = sc.filter
    return (
        config.vehicle_model,
        sc.dt_s,
        sc.steps,
        len(sc.vessels),
        (f.target_model, f.q_tilde, f.convergence_sigma_m, f.robust, f.gate_nis, f.huber_k),
        (f.fusion, f.iterations),
        initialiser_params(sc),
        sc.sensor,
        sc.control,
        sc.unicycle,
        sc.multirotor,
    )


def run_batch(
    configs: Sequence[BatchConfig],
    progress: ProgressCallback | None = None,
    workers: int = 1,
) -> tuple[list[RunData], float]:
    """Run every configuration; returns the runs in input order and the simulation's wall time.

    Configurations that share the step parameters (:func:`_merge_key`) fly in one loop; its rows
    are cut into ``workers`` contiguous chunks of about equal agent counts, flown in that many
    processes and joined again. Results do not depend on ``workers``.
    """
    t0 = time.perf_counter()
    groups: dict[tuple[object, ...], list[int]] = {}
    for i, c in enumerate(configs):
        groups.setdefault(_merge_key(c), []).append(i)
    results: list[RunData | None] = [None] * len(configs)
    for indices in groups.values():
        group = tuple(configs[i] for i in indices)
        rows = tuple((ci, seed) for ci, c in enumerate(group) for seed in range(c.seeds))
        chunks = _chunks(group, rows, workers)
        if len(chunks) == 1:
            joined = _fly(group, rows, progress)
        else:
            _load_kernels_before_fork(group, chunks[0])
            joined = _fly_in_processes(group, chunks, progress)
        runs = _split_runs(_Plan(configs=group, rows=rows), joined)
        runs = with_bounds([c.scenario for c in group], runs)  # centralised EKF and PCRB
        for i, run in zip(indices, runs, strict=True):
            results[i] = run
    wall = time.perf_counter() - t0
    return [r for r in results if r is not None], wall


def _load_kernels_before_fork(
    group: Sequence[BatchConfig], rows: Sequence[tuple[int, int]]
) -> None:
    """With numba, fly ``rows`` for two steps here, so that the compiled kernels (about a second
    of CPU to load, per process) are loaded once and inherited by the forked workers; without
    it (or with ``HULLWATCH_COMPILED=0``), nothing."""
    first = group[0].scenario
    filters = sum(group[ci].scenario.trackers for ci, _ in rows) * len(first.vessels)
    if filters < dekf.COMPILED_MIN_BATCH or compiled.kernels() is None:
        return  # a batch this small runs numpy's path: nothing to load
    short = [replace(c, scenario=replace(c.scenario, duration_s=first.dt_s)) for c in group]
    _fly(short, rows, None)


def _chunks(
    group: Sequence[BatchConfig], rows: Sequence[tuple[int, int]], workers: int
) -> list[tuple[tuple[int, int], ...]]:
    """Contiguous row chunks with about equal numbers of agents (trackers)."""
    sizes = np.array([group[ci].scenario.trackers for ci, _ in rows], dtype=np.float64)
    if workers <= 1 or len(rows) < 2:
        return [tuple(rows)]
    bounds = np.searchsorted(np.cumsum(sizes), sizes.sum() * np.arange(1, workers) / workers)
    edges = [0, *sorted({int(b) + 1 for b in bounds if 0 < b + 1 < len(rows)}), len(rows)]
    return [tuple(rows[a:b]) for a, b in itertools.pairwise(edges) if b > a]


def _fly_in_processes(
    group: Sequence[BatchConfig],
    chunks: Sequence[tuple[tuple[int, int], ...]],
    progress: ProgressCallback | None,
) -> dict[str, FloatArray]:
    """Fly the chunks in forked processes writing into shared memory (nothing is pickled)."""
    if "fork" not in mp.get_all_start_methods():  # pragma: no cover - macOS/Windows spawn
        return _fly(group, [r for c in chunks for r in c], progress)
    ctx = mp.get_context("fork")
    first = group[0].scenario
    n_agents = sum(group[ci].scenario.trackers for c in chunks for ci, _ in c)
    n_rows = sum(len(c) for c in chunks)
    shapes = _history_shapes(n_agents, n_rows, first.steps + 1, len(first.vessels))
    out = {name: _shared_array(shape) for name, shape in shapes.items()}
    queue = ctx.Queue()
    procs = []
    agent0 = row0 = 0
    for chunk in chunks:
        proc = ctx.Process(
            target=_fly_child, args=(group, chunk, queue, out, agent0, row0), daemon=True
        )
        proc.start()
        procs.append(proc)
        agent0 += sum(group[ci].scenario.trackers for ci, _ in chunk)
        row0 += len(chunk)
    errors: list[str] = []
    try:
        while any(p.is_alive() for p in procs) or not queue.empty():
            try:
                kind, value = queue.get(timeout=0.1)
            except Exception:  # queue.Empty
                continue
            if kind == "progress" and progress is not None:
                progress(int(value))
            elif kind == "error":
                errors.append(str(value))
    finally:
        for p in procs:
            p.join(timeout=5)
            if p.is_alive():  # pragma: no cover - only on a crash elsewhere
                p.terminate()
    if errors or any(p.exitcode != 0 for p in procs):
        raise RuntimeError("batch worker failed: " + (errors[0] if errors else "killed"))
    return out


def _shared_array(shape: tuple[int, ...]) -> FloatArray:
    """A float64 array in anonymous shared memory, written by forked children."""
    size = int(np.prod(shape)) * 8
    buffer = mmap.mmap(-1, max(size, 8))
    return np.frombuffer(buffer, dtype=np.float64, count=int(np.prod(shape))).reshape(shape)


def _fly_child(
    group: Sequence[BatchConfig],
    rows: Sequence[tuple[int, int]],
    queue: Any,
    out: dict[str, FloatArray],
    agent_offset: int,
    row_offset: int,
) -> None:
    try:
        _fly(
            group, rows, lambda units: queue.put(("progress", units)), out, agent_offset, row_offset
        )
    except BaseException as exc:  # reported to the parent, which raises it
        queue.put(("error", f"{type(exc).__name__}: {exc}"))
        raise SystemExit(1) from None


def total_progress_units(configs: Sequence[BatchConfig]) -> int:
    """Progress units reported by :func:`run_batch` (one per row and step)."""
    return sum(-(-c.scenario.steps // 50) * 50 * c.seeds for c in configs)
