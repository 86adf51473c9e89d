"""``hullwatch-gcs replay DIR``: re-run the estimator core from a run's recorded inputs.

For each ``companion-<sysid>.jsonl`` the companion's filter is rebuilt from the scenario's
priors and stepped through its records exactly as ``estimator.runtime`` does: a prediction
over any skipped steps, :func:`estimator.core.tracker.correct` with the step's ranges and pose,
then :func:`estimator.core.tracker.fuse_predict_control` with the replayed own message and the
neighbours' recorded messages (Metropolis weights from the recorded degrees and neighbour
list), the recorded peer γ, slot and pose. The replayed estimates (position, velocity, σ) are
compared with the recorded ones; the exit code is non-zero if any deviation exceeds the
tolerance (1e-9 by default). A late joiner's adoption of a neighbour's message is replayed too.

Also reported, for information: the largest relative deviation of the replayed own DEKF message
and of γ. The law's inputs are read from each record's ``law_position_ned_m`` and
``law_rotation`` (the measured attitude with ``rates``, the virtual one with ``velocity``);
records written before those fields existed give γ for the ``rates`` profile only.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from estimator.core.cli_values import examples
from estimator.core.dekf import metropolis_row
from estimator.core.initialiser import (
    InitialiserParams,
    empty_window,
    initialise_tracker,
    search_circle_state,
)
from estimator.core.rotation import euler_to_rotation
from estimator.core.scenario import (
    ScenarioError,
    initial_tracker_states,
    initialiser_params,
    search_radius_flown_m,
    target_priors,
    tracker_params,
)
from estimator.core.tracker import (
    InformationMessage,
    TrackerParams,
    TrackerState,
    correct,
    fuse_predict_control,
    initial_tracker_state,
    predict_only,
)
from estimator.core.types import FloatArray
from gcs.records import CompanionRecords, RecordError, load_run_records
from gcs.report import RunSettings, add_scenario_options, resolve_settings

__all__ = ["ReplayResult", "register", "replay_companion", "replay_run", "run"]

_PROG = "hullwatch-gcs replay"
_STEP_WINDOW = 50  # the companion's: fleet time further back than this is a restart
EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2


@dataclass(frozen=True, slots=True)
class ReplayResult:
    """One companion's replay."""

    sysid: int
    steps: int
    max_estimate_deviation: float  # max |replayed − recorded| over estimates and σ [m, m/s]
    worst_k: int | None  # the step of that maximum
    max_message_deviation: float  # max relative deviation of the own DEKF message
    max_gamma_deviation_rad: float | None  # None: records without the law inputs, velocity
    joined_at_k: int | None


def _message(
    entry: Mapping[str, Any], target_ids: Sequence[int], n: int, where: str
) -> tuple[FloatArray, FloatArray, int]:
    """(z̃ (M, n), Ω̃ (M, n, n), degree) of one recorded ``fused`` entry."""
    rows, cols = np.triu_indices(n)
    by_id = {t.get("id"): t for t in entry.get("targets", []) if isinstance(t, Mapping)}
    z = np.empty((len(target_ids), n))
    omega = np.empty((len(target_ids), n, n))
    for j, tid in enumerate(target_ids):
        t = by_id.get(tid)
        if t is None:
            raise RecordError(f"{where}: fused message of sysid {entry.get('sysid')} lacks {tid}")
        vec = np.asarray(t.get("information_vector"), dtype=np.float64)
        upper = np.asarray(t.get("information_matrix_upper"), dtype=np.float64)
        if vec.shape != (n,) or upper.shape != (rows.size,):
            raise RecordError(f"{where}: fused message of sysid {entry.get('sysid')}: bad shape")
        z[j] = vec
        omega[j][rows, cols] = upper
        omega[j][cols, rows] = upper
    degree = entry.get("degree")
    if isinstance(degree, bool) or not isinstance(degree, int) or degree < 0:
        raise RecordError(f"{where}: fused message without a valid degree")
    return z, omega, degree


def _estimates(line: Mapping[str, Any], target_ids: Sequence[int], where: str) -> FloatArray:
    """Recorded [position (3), velocity (3), σ] per target, (M, 7)."""
    by_id = {e.get("id"): e for e in line.get("estimates", []) if isinstance(e, Mapping)}
    out = np.empty((len(target_ids), 7))
    for j, tid in enumerate(target_ids):
        e = by_id.get(tid)
        if e is None:
            raise RecordError(f"{where}: no estimate of target {tid}")
        out[j, :3] = e.get("position_ned_m")
        out[j, 3:6] = e.get("velocity_ned_mps")
        out[j, 6] = e.get("sigma_position_m")
    return out


def _relative(a: FloatArray, b: FloatArray) -> float:
    return float(np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b)))) if a.size else 0.0


def replay_companion(
    records: CompanionRecords,
    params: TrackerParams,
    prior_mean: FloatArray,
    prior_covariance: FloatArray,
    gamma0_rad: float,
    target_ids: Sequence[int],
    *,
    profile: str = "rates",
    height_offset_m: float = 0.0,
    initialiser: InitialiserParams | None = None,
    search_circle_radius_m: float = 0.0,
) -> ReplayResult:
    """Step one companion's core through its records; see the module docstring.

    ``initialiser`` (prior = "none"): the companion's track initialiser and its search circle.
    """
    n = int(prior_mean.shape[-1])
    index = {tid: j for j, tid in enumerate(target_ids)}
    state: TrackerState = initial_tracker_state(
        params, prior_mean, prior_covariance, np.asarray(gamma0_rad)
    )
    window = None
    if initialiser is not None:
        window = empty_window((), initialiser.window_epochs, len(target_ids))
        state = search_circle_state(state, initialiser.search_centre_ne_m, search_circle_radius_m)
    last: int | None = None
    joining = False
    joined_at: int | None = None
    worst, worst_k = 0.0, None
    worst_message = 0.0
    worst_gamma: float | None = None
    steps = 0
    for number, line in enumerate(records.lines, start=1):
        where = f"{records.path}: record {number}"
        k = int(line["k"])
        if last is not None and k <= last:
            if k < last - _STEP_WINDOW:
                last = None  # the companion restarted its step count (fleet time went back)
            else:
                continue
        if last is not None and k - last > 1:
            state = predict_only(params, state, k - last - 1)
        elif last is None and k > 0:
            joining = True
        position = np.asarray(line["position_ned_m"], dtype=np.float64)
        attitude = np.asarray(line["attitude_rad"], dtype=np.float64)
        ranges = np.full(len(target_ids), np.nan)
        for r in line.get("ranges", []):
            j = index.get(r.get("id"))
            if j is not None:
                ranges[j] = float(r["range_m"])  # the last of a target's ranges wins
        if initialiser is not None and window is not None:
            window, state, ranges, _ = initialise_tracker(
                params.model, initialiser, window, state, ranges, position, float(line["t_s"])
            )
        with np.errstate(all="ignore"):
            state, own = correct(params, state, ranges, position)
        fused = line.get("fused")
        if not isinstance(fused, list) or not fused:
            raise RecordError(f"{where}: no 'fused' messages")
        z_rec, om_rec, _ = _message(fused[0], target_ids, n, where)
        peers = [_message(e, target_ids, n, where) for e in fused[1:]]
        if joining and peers:
            # The companion adopts its first present neighbour's message and the neighbours'
            # mean (γ, γ̇).
            own = InformationMessage(information_vector=peers[0][0], information_matrix=peers[0][1])
            peer_gamma = line.get("peer_gamma", [])
            if peer_gamma:
                state = TrackerState(
                    mean=state.mean,
                    covariance=state.covariance,
                    gamma_rad=np.asarray(np.mean([g["gamma_rad"] for g in peer_gamma])),
                    gamma_rate_rad_s=np.asarray(
                        np.mean([g["gamma_rate_rad_s"] for g in peer_gamma])
                    ),
                    held_centre_ned_m=state.held_centre_ned_m,
                    held_radius_m=state.held_radius_m,
                )
            joining = False
            joined_at = k
        worst_message = max(
            worst_message,
            _relative(own.information_vector, z_rec),
            _relative(own.information_matrix, om_rec),
        )
        position_law, rotation, law_known = _law_inputs(line, position, attitude, height_offset_m)
        if law_known or profile == "rates":
            gap = abs(float(state.gamma_rad) - float(line["gamma_rad"]))
            worst_gamma = gap if worst_gamma is None else max(worst_gamma, gap)
        neighbours = line.get("neighbours", [])
        missing = len(neighbours) - len(peers)
        weights = metropolis_row(
            len(neighbours),
            np.asarray([p[2] for p in peers], dtype=np.float64),
            missing_peers=max(missing, 0),
        )
        vectors = np.stack([own.information_vector, *(p[0] for p in peers)])
        matrices = np.stack([own.information_matrix, *(p[1] for p in peers)])
        peer_gamma = line.get("peer_gamma", [])
        gn = np.asarray([g["gamma_rad"] for g in peer_gamma], dtype=np.float64)
        gr = np.asarray([g["gamma_rate_rad_s"] for g in peer_gamma], dtype=np.float64)
        with np.errstate(all="ignore"):
            state, _u, _g, diag = fuse_predict_control(
                params,
                state,
                weights,
                InformationMessage(information_vector=vectors, information_matrix=matrices),
                gn,
                gr,
                np.ones(len(gn)),
                np.asarray(float(line["slot_rad"])),
                position_law,
                rotation,
                float(line["t_s"]),
            )
        replayed = np.concatenate(
            [
                diag.estimate_position_ned_m,
                diag.estimate_velocity_ned_mps,
                diag.sigma_position_m[..., np.newaxis],
            ],
            axis=-1,
        )
        deviation = float(np.max(np.abs(replayed - _estimates(line, target_ids, where))))
        if not math.isfinite(deviation):
            deviation = math.inf
        if worst_k is None or deviation > worst:
            worst, worst_k = deviation, k
        last = k
        steps += 1
    return ReplayResult(
        sysid=records.sysid,
        steps=steps,
        max_estimate_deviation=worst,
        worst_k=worst_k,
        max_message_deviation=worst_message,
        max_gamma_deviation_rad=worst_gamma,
        joined_at_k=joined_at,
    )


def _law_inputs(
    line: Mapping[str, Any], position: FloatArray, attitude: FloatArray, height_offset_m: float
) -> tuple[FloatArray, FloatArray, bool]:
    """The position and attitude (a rotation) the law was given, and whether they were recorded."""
    law_position, law_rotation = line.get("law_position_ned_m"), line.get("law_rotation")
    if law_position is not None and law_rotation is not None:
        return (
            np.asarray(law_position, dtype=np.float64).reshape(3),
            np.asarray(law_rotation, dtype=np.float64).reshape(3, 3),
            True,
        )
    return position + np.array([0.0, 0.0, height_offset_m]), euler_to_rotation(attitude), False


def replay_run(directory: Path, settings: RunSettings) -> list[ReplayResult]:
    """Replay every companion of a run folder."""
    records = load_run_records(directory, truth_required=False)
    sc = settings.scenario
    params = tracker_params(sc)
    prior_mean, prior_cov = target_priors(sc)
    target_ids = [v.id for v in sc.vessels]
    results = []
    for sysid, comp in sorted(records.companions.items()):
        trackers = max(sc.trackers, sysid)
        _pos, _att, gammas = initial_tracker_states(
            dataclasses.replace(sc, trackers=trackers), "paper_safe"
        )
        try:
            results.append(
                replay_companion(
                    comp,
                    params,
                    prior_mean,
                    prior_cov,
                    float(gammas[sysid - 1]),
                    target_ids,
                    profile=settings.profile,
                    height_offset_m=settings.height_offset_m,
                    initialiser=initialiser_params(sc),
                    search_circle_radius_m=search_radius_flown_m(sc),
                )
            )
        except (KeyError, TypeError) as exc:
            raise RecordError(f"{comp.path}: malformed record ({exc!r})") from None
    return results


def register(subparsers: Any) -> None:
    """Add the ``replay`` subcommand."""
    p = subparsers.add_parser(
        "replay",
        help="re-run the estimator core from a run's recorded inputs and compare the estimates",
        description="Replay each companion-<sysid>.jsonl through the DEKF core (ranges, pose, "
        "neighbours' messages, peer γ, slot) and print the largest deviation of the estimates "
        "from the recorded ones; exit 1 if one exceeds --tolerance.",
        epilog=examples(
            "hullwatch-gcs replay runs/20260101-120000",
            "hullwatch-gcs replay runs/sitl --tolerance 1e-6",
        ),
    )
    p.add_argument("dir", type=Path, metavar="DIR", help="run folder")
    add_scenario_options(p)
    p.add_argument("--tolerance", type=float, default=1e-9, help="largest deviation allowed")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """The ``replay`` subcommand; returns the exit code."""
    directory: Path = args.dir
    if not (math.isfinite(args.tolerance) and args.tolerance >= 0):
        print(f"{_PROG}: error: --tolerance must be a finite number >= 0", file=sys.stderr)
        return EXIT_USAGE
    try:
        default_n = len(list(directory.glob("companion-*.jsonl"))) if directory.is_dir() else 0
        settings = resolve_settings(
            directory,
            case=args.case,
            scenario_path=args.scenario,
            trackers=args.trackers,
            vehicle_model=args.vehicle_model,
            default_trackers=default_n or None,
        )
    except (ScenarioError, ValueError, OSError) as exc:
        print(f"{_PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        results = replay_run(directory, settings)
    except (RecordError, ValueError, np.linalg.LinAlgError) as exc:
        print(f"{_PROG}: error: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    failed = False
    for r in results:
        ok = r.max_estimate_deviation <= args.tolerance
        failed |= not ok
        gamma = (
            "n/a (velocity profile, records without law inputs)"
            if r.max_gamma_deviation_rad is None
            else f"{r.max_gamma_deviation_rad:.3g} rad"
        )
        joined = "" if r.joined_at_k is None else f", joined at k={r.joined_at_k}"
        print(
            f"companion {r.sysid}: {r.steps} steps, max estimate deviation "
            f"{r.max_estimate_deviation:.3g} (at k={r.worst_k}), own message "
            f"{r.max_message_deviation:.3g} (relative), γ {gamma}{joined} — "
            + ("ok" if ok else f"ABOVE tolerance {args.tolerance:g}"),
            flush=True,
        )
    return EXIT_FAILURE if failed else EXIT_OK
