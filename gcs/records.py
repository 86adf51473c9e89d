"""Read a run folder's records (docs/design.md §6) into the batch runner's :class:`RunData`.

Pure parsing and numpy: ``truth.jsonl`` (simulator) and ``companion-<sysid>.jsonl`` (one per
companion) become one seed of a :class:`gcs.metrics.RunData`, aligned on fleet time: sample k is
filter step k = round(t / Δt), kept when the truth and every companion have it. A truncated last
line (a process killed while writing) is ignored; anything else malformed is a
:class:`RecordError` naming the file, the line and the field.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from estimator.core.types import FloatArray
from gcs.metrics import RunData

__all__ = [
    "CompanionRecords",
    "RecordError",
    "RunRecords",
    "engaged_at",
    "load_run_records",
    "read_jsonl",
    "run_data_from_records",
]

TRUTH_FILE = "truth.jsonl"
_COMPANION_FILE = re.compile(r"^companion-(\d+)\.jsonl$")


class RecordError(ValueError):
    """A missing, empty or corrupt record (the message is one line)."""


@dataclass(frozen=True, slots=True)
class CompanionRecords:
    """One companion's lines by step k (a later line of the same k wins)."""

    sysid: int
    path: Path
    by_step: Mapping[int, Mapping[str, Any]]
    lines: Sequence[Mapping[str, Any]]


@dataclass(frozen=True, slots=True)
class RunRecords:
    """A run folder's parsed records."""

    directory: Path
    truth: Sequence[Mapping[str, Any]]
    companions: Mapping[int, CompanionRecords]


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """The JSON objects of a JSONL file, one per non-blank line.

    A last line that does not parse and has no final newline is a write cut short and is
    dropped; any other bad line raises :class:`RecordError` with its line number.
    """
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except FileNotFoundError:
        raise RecordError(f"{path}: no such file") from None
    except UnicodeDecodeError as exc:
        raise RecordError(f"{path}: not UTF-8 text ({exc.reason})") from None
    except OSError as exc:
        raise RecordError(f"{path}: cannot read ({exc.strerror})") from None
    lines = text.split("\n")
    out: list[dict[str, Any]] = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            value = json.loads(line)
        except json.JSONDecodeError as exc:
            if number == len(lines):  # no newline after it: truncated by a kill
                break
            raise RecordError(f"{path}:{number}: not JSON ({exc.msg})") from None
        if not isinstance(value, dict):
            raise RecordError(f"{path}:{number}: expected a JSON object")
        out.append(value)
    return out


def load_run_records(directory: Path, *, truth_required: bool = True) -> RunRecords:
    """Parse ``truth.jsonl`` and every ``companion-<sysid>.jsonl`` of a run folder.

    ``truth_required=False`` (replay: a real flight has no truth) reads the companions only
    when there is no ``truth.jsonl``.
    """
    if not directory.is_dir():
        raise RecordError(f"{directory}: no such run folder")
    truth: list[dict[str, Any]] = []
    if truth_required or (directory / TRUTH_FILE).exists():
        truth = read_jsonl(directory / TRUTH_FILE)
        if truth_required and not truth:
            raise RecordError(f"{directory / TRUTH_FILE}: no records")
    companions: dict[int, CompanionRecords] = {}
    for path in sorted(directory.iterdir()):
        match = _COMPANION_FILE.match(path.name)
        if match is None:
            continue
        sysid = int(match.group(1))
        lines = read_jsonl(path)
        if not lines:
            continue  # a companion that never completed a step
        by_step: dict[int, Mapping[str, Any]] = {}
        for number, line in enumerate(lines, start=1):
            k = line.get("k")
            if isinstance(k, bool) or not isinstance(k, int):
                raise RecordError(f"{path}: record {number}: 'k' must be an integer")
            by_step[k] = line
        companions[sysid] = CompanionRecords(sysid, path, by_step, lines)
    if not companions:
        raise RecordError(f"{directory}: no companion-<sysid>.jsonl with records")
    return RunRecords(directory, truth, companions)


def _field(line: Mapping[str, Any], name: str, where: str) -> Any:
    if name not in line:
        raise RecordError(f"{where}: missing field {name!r}")
    return line[name]


def _array(value: Any, shape: tuple[int, ...], what: str) -> FloatArray:
    try:
        out = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise RecordError(f"{what}: expected numbers") from None
    if out.shape != shape:
        raise RecordError(f"{what}: expected shape {shape}, got {out.shape}")
    if not np.all(np.isfinite(out)):
        raise RecordError(f"{what}: non-finite value")
    return out


def _truth_by_step(records: RunRecords, dt_s: float) -> dict[int, Mapping[str, Any]]:
    out: dict[int, Mapping[str, Any]] = {}
    path = records.directory / TRUTH_FILE
    for number, line in enumerate(records.truth, start=1):
        t = _field(line, "t_s", f"{path}: record {number}")
        if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
            raise RecordError(f"{path}: record {number}: 't_s' must be a finite number")
        out[round(t / dt_s)] = line
    return out


def _per_target(
    line: Mapping[str, Any], ids: Sequence[int], list_key: str, key: str, where: str
) -> list[Any]:
    """``key`` of each target in ``ids`` from the list ``line[list_key]`` of {"id", …}."""
    entries = _field(line, list_key, where)
    if not isinstance(entries, list):
        raise RecordError(f"{where}: {list_key!r} must be a list")
    by_id = {e.get("id"): e for e in entries if isinstance(e, Mapping)}
    rows = []
    for tid in ids:
        entry = by_id.get(tid)
        if entry is None:
            raise RecordError(f"{where}: {list_key!r} has no entry for target {tid}")
        rows.append(entry.get(key))
    return rows


def _targets(
    line: Mapping[str, Any], ids: Sequence[int], list_key: str, key: str, where: str
) -> FloatArray:
    """(M, 3) of ``key`` for targets ``ids``."""
    rows = _per_target(line, ids, list_key, key, where)
    return _array(rows, (len(ids), 3), f"{where}: {list_key}.{key}")


def engaged_at(companion: CompanionRecords, k: int) -> bool:
    """True if the companion's record of step k says it was streaming setpoints."""
    line = companion.by_step.get(k)
    return line is not None and line.get("engagement") == "streaming"


def run_data_from_records(
    records: RunRecords,
    *,
    dt_s: float,
    u_min: Sequence[float],
    u_max: Sequence[float],
    case: str,
    target_model: str = "paper",
    vehicle_model: str = "unicycle",
    initial_state: str = "paper_safe",
    sysids: Sequence[int] | None = None,
    align: str = "fleet",
) -> RunData:
    """One seed of :class:`RunData` from a run's records, on the steps every file has.

    ``align`` "fleet": sample k at t = k·Δt. "engagement" (real autopilots, which take off
    before they track): only the steps from the first one at which every companion was
    streaming setpoints, with t = 0 there, so that [50, 200] s means engagement time.

    Targets are those of the first truth line, by id; trackers the companions, by sysid.
    From the truth: the targets' positions and velocities. From each companion's line of step k
    (what its core used and computed at k): the tracker's pose, the applied input ``u``, the
    estimates with σ, the centre, radius, reference point, γ and slot.

    Parameters
    ----------
    records : RunRecords
    dt_s : float
        Filter step Δt [s]; sample k is at t = k·Δt.
    u_min, u_max : sequence of float
        The input limits (4,) the run used.
    case, target_model, vehicle_model, initial_state : str
        Labels carried into metrics.json.
    sysids : sequence of int, optional
        The trackers to include (default: every companion file).

    Raises
    ------
    RecordError
        No common step, or a line lacking a field or with a wrong shape.
    """
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ValueError("dt_s must be finite and > 0")
    if align not in ("fleet", "engagement"):
        raise ValueError(f"align {align!r} must be fleet or engagement")
    chosen = sorted(records.companions) if sysids is None else sorted(sysids)
    missing = [s for s in chosen if s not in records.companions]
    if missing:
        raise RecordError(f"{records.directory}: no records of companion(s) {missing}")
    truth = _truth_by_step(records, dt_s)
    companions = [records.companions[s] for s in chosen]
    steps = sorted(set(truth).intersection(*(set(c.by_step) for c in companions)))
    if not steps:
        raise RecordError(
            f"{records.directory}: the truth and the companions' records share no step"
        )
    k0 = 0
    if align == "engagement":
        engaged = [k for k in steps if all(engaged_at(c, k) for c in companions)]
        if not engaged:
            raise RecordError(
                f"{records.directory}: the companions were never all streaming setpoints "
                "(no engagement to align on; use --align fleet)"
            )
        k0 = engaged[0]
        steps = [k for k in steps if k >= k0]
    first_targets = _field(records.truth[0], "targets", f"{records.directory / TRUTH_FILE}")
    if not isinstance(first_targets, list) or not first_targets:
        raise RecordError(f"{records.directory / TRUTH_FILE}: no targets")
    try:
        ids = sorted(int(e["id"]) for e in first_targets)
    except (TypeError, KeyError, ValueError):
        raise RecordError(f"{records.directory / TRUTH_FILE}: a target without an id") from None
    n_t, n_n, n_m = len(steps), len(companions), len(ids)

    target_p = np.empty((1, n_t, n_m, 3))
    target_v = np.empty((1, n_t, n_m, 3))
    per = {
        name: np.empty((1, n_t, n_n, *shape))
        for name, shape in (
            ("pos", (3,)),
            ("att", (3,)),
            ("u", (4,)),
            ("est_p", (n_m, 3)),
            ("est_v", (n_m, 3)),
            ("sig", (n_m,)),
            ("ref", (3,)),
            ("cen", (3,)),
            ("rad", ()),
            ("gam", ()),
            ("slot", ()),
        )
    }
    nis = np.full((1, n_t, n_n, n_m), np.nan)
    weight = np.full((1, n_t, n_n, n_m), np.nan)
    column = {tid: j for j, tid in enumerate(ids)}
    for ti, k in enumerate(steps):
        where = f"{records.directory / TRUTH_FILE}: step {k}"
        target_p[0, ti] = _targets(truth[k], ids, "targets", "position_ned_m", where)
        target_v[0, ti] = _targets(truth[k], ids, "targets", "velocity_ned_mps", where)
        for ni, comp in enumerate(companions):
            line = comp.by_step[k]
            w = f"{comp.path}: step {k}"
            per["pos"][0, ti, ni] = _array(_field(line, "position_ned_m", w), (3,), f"{w}: pose")
            per["att"][0, ti, ni] = _array(_field(line, "attitude_rad", w), (3,), f"{w}: attitude")
            per["u"][0, ti, ni] = _array(_field(line, "u", w), (4,), f"{w}: u")
            per["est_p"][0, ti, ni] = _targets(line, ids, "estimates", "position_ned_m", w)
            per["est_v"][0, ti, ni] = _targets(line, ids, "estimates", "velocity_ned_mps", w)
            sig = _per_target(line, ids, "estimates", "sigma_position_m", w)
            per["sig"][0, ti, ni] = _array(sig, (n_m,), f"{w}: estimates.sigma_position_m")
            per["ref"][0, ti, ni] = _array(
                _field(line, "reference_point_ned_m", w), (3,), f"{w}: reference_point_ned_m"
            )
            per["cen"][0, ti, ni] = _array(_field(line, "centre_ned_m", w), (3,), f"{w}: centre")
            for key, name in (("rad", "radius_m"), ("gam", "gamma_rad"), ("slot", "slot_rad")):
                per[key][0, ti, ni] = _array(_field(line, name, w), (), f"{w}: {name}")
            _range_checks(line.get("ranges"), column, nis[0, ti, ni], weight[0, ti, ni])
    return RunData(
        case=case,
        trackers=n_n,
        target_model=target_model,
        vehicle_model=vehicle_model,
        initial_state=initial_state,
        seeds=1,
        t_s=(np.asarray(steps, dtype=np.float64) - k0) * dt_s,
        target_position_ned_m=target_p,
        target_velocity_ned_mps=target_v,
        tracker_position_ned_m=per["pos"],
        tracker_attitude_rad=per["att"],
        control_u=per["u"],
        estimate_position_ned_m=per["est_p"],
        estimate_velocity_ned_mps=per["est_v"],
        sigma_position_m=per["sig"],
        reference_point_ned_m=per["ref"],
        centre_ned_m=per["cen"],
        radius_m=per["rad"],
        gamma_rad=per["gam"],
        slot_rad=per["slot"],
        u_min=np.asarray(u_min, dtype=np.float64),
        u_max=np.asarray(u_max, dtype=np.float64),
        nis=nis if np.isfinite(weight).any() else None,
        range_weight=weight if np.isfinite(weight).any() else None,
    )


def _range_checks(
    ranges: Any, column: dict[int, int], nis_out: FloatArray, weight_out: FloatArray
) -> None:
    """Each recorded range's NIS and robust weight into (M,) rows (records without them: NaN)."""
    if not isinstance(ranges, list):
        return
    for entry in ranges:
        if not isinstance(entry, dict):
            continue
        j = column.get(entry.get("id"))  # type: ignore[arg-type]
        nis, weight = entry.get("nis"), entry.get("weight")
        if j is None or not isinstance(nis, int | float) or not isinstance(weight, int | float):
            continue
        nis_out[j], weight_out[j] = float(nis), float(weight)
