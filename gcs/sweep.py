"""``hullwatch-gcs sweep``: batches over a grid of scenario parameters, locally or on Dask.

A sweep file names a base scenario and axes (dotted scenario field names, each with a list of
values). Every grid point of the cartesian product is one batch configuration; its seeds are cut
into work units (grid point, seed chunk), flown by :func:`run_unit` in a local process pool or on
a Dask distributed cluster (``--scheduler tcp://HOST:PORT``). Each unit seeds its generators
from the seed alone, exactly as :mod:`gcs.batch` does, so the table does not depend on where,
in which order or in how many chunks the units run.

The file format, the table's columns and the cluster setup are in docs/sweeps.md.
"""

from __future__ import annotations

import argparse
import csv
import importlib
import itertools
import json
import math
import multiprocessing as mp
import os
import sys
import time
import tomllib
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, fields, is_dataclass, replace
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from estimator.core import cli_values
from estimator.core.scenario import Scenario, ScenarioError, scenario_from_mapping
from estimator.core.types import FloatArray
from gcs.cli_base import EXIT_FAILURE, EXIT_OK, EXIT_USAGE
from gcs.metrics import RunData, compute_run_metrics, rmse_series

__all__ = [
    "Axis",
    "SweepError",
    "SweepSpec",
    "UnitResult",
    "WorkUnit",
    "check_axis_name",
    "grid_points",
    "load_sweep",
    "parse_sweep",
    "point_config",
    "register",
    "run_sweep",
    "run_unit",
    "sweep_rows",
    "work_units",
]

ProgressCallback = Callable[[int, int], None]  # (units done, units total)

_VEHICLE_MODELS = ("unicycle", "multirotor")
_TOP_KEYS = ("sweep", "scenario", "axes")
_SWEEP_KEYS = ("seeds", "chunk_seeds", "vehicle_model", "scenario")
#: Scalar top-level Scenario fields an axis may set (sections and vessels are dotted).
_NOT_AXES = ("tracker_states", "vessels")


#: A grid larger than this is refused before anything is built (a typo, not an experiment).
MAX_GRID_POINTS = 100_000


class SweepError(ValueError):
    """A sweep file or axis is invalid; the message is one line naming the key or axis."""


# --- the sweep description (pure) --------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class Axis:
    """One axis: a dotted field name (``sensor.sigma_m``) and its values, in file order."""

    name: str
    values: tuple[Any, ...]

    def __post_init__(self) -> None:
        if not self.values:
            raise SweepError(f"axis '{_shown(self.name)}': needs at least one value")
        seen: list[Any] = []
        for v in self.values:
            if v in seen:
                raise SweepError(f"axis '{_shown(self.name)}': value {_text(v)} is listed twice")
            seen.append(v)


@dataclass(frozen=True, slots=True, kw_only=True)
class SweepSpec:
    """A whole sweep: the base scenario (as a TOML mapping), the axes and the seeds."""

    base: Mapping[str, Any]
    axes: tuple[Axis, ...]
    seeds: int = 10
    chunk_seeds: int = 5
    vehicle_model: str = "unicycle"
    base_name: str | None = None  # a scenario file's stem when it names no case/name

    def __post_init__(self) -> None:
        for key in ("seeds", "chunk_seeds"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise SweepError(f"sweep.{key} must be an integer >= 1, got {_text(value)}")
        if self.vehicle_model not in _VEHICLE_MODELS:
            raise SweepError("sweep.vehicle_model must be 'unicycle' or 'multirotor'")
        if not self.axes:
            raise SweepError("axes: at least one axis is required")
        names = [a.name for a in self.axes]
        if len(set(names)) != len(names):
            raise SweepError("axes: an axis is listed twice")


@dataclass(frozen=True, slots=True)
class WorkUnit:
    """Seeds ``seed_start … seed_stop − 1`` of grid point ``point``."""

    point: int
    seed_start: int
    seed_stop: int


def grid_points(axes: Sequence[Axis]) -> list[tuple[Any, ...]]:
    """The cartesian product of the axes' values, first axis slowest (row-major)."""
    return list(itertools.product(*(a.values for a in axes)))


def work_units(n_points: int, seeds: int, chunk_seeds: int) -> list[WorkUnit]:
    """Every (grid point, seed chunk): seeds 0 … seeds − 1 cut in chunks of ``chunk_seeds``."""
    return [
        WorkUnit(p, a, min(a + chunk_seeds, seeds))
        for p in range(n_points)
        for a in range(0, seeds, chunk_seeds)
    ]


def check_axis_name(name: str, base: Scenario) -> None:
    """Raise :class:`SweepError` unless ``name`` is a field an axis can set.

    Accepted: ``vehicle_model``, ``case``, a scalar Scenario field (``trackers``, ``dt_s`` …),
    ``SECTION.FIELD`` for a section (``sensor``, ``filter``, ``control``, ``unicycle``,
    ``multirotor``, ``graph``, ``origin``), ``vessels.FIELD`` (every vessel) and
    ``vessels.ID.FIELD`` (the vessel with that id).
    """
    parts = name.split(".")
    top = {f.name: f for f in fields(Scenario)}
    sections = {k for k in top if is_dataclass(getattr(base, k))}
    head = parts[0]
    vessel_fields = [f.name for f in fields(type(base.vessels[0])) if f.name != "id"]
    if head in ("vehicle_model", "case") and len(parts) == 1:
        return
    if head in sections:
        known = [f.name for f in fields(getattr(base, head))]
        if len(parts) == 2 and parts[1] in known:
            return
        raise SweepError(f"axis '{_shown(name)}': unknown field; {head} fields: {', '.join(known)}")
    if head == "vessels":
        if len(parts) == 2 and parts[1] in vessel_fields:
            return
        if len(parts) == 3 and parts[2] in vessel_fields:
            ids = [str(v.id) for v in base.vessels]
            if parts[1] in ids:
                return
            raise SweepError(
                f"axis '{_shown(name)}': no vessel with id {parts[1]} (ids: {', '.join(ids)})"
            )
        raise SweepError(
            f"axis '{_shown(name)}': use vessels.FIELD or vessels.ID.FIELD; vessel fields: "
            + ", ".join(vessel_fields)
        )
    scalars = [k for k in top if k not in sections and k not in _NOT_AXES]
    if len(parts) == 1 and head in scalars:
        return
    raise SweepError(
        f"axis '{_shown(name)}': unknown field; use vehicle_model, case, "
        f"{', '.join(scalars)}, SECTION.FIELD ({', '.join(sorted(sections))}) or vessels.FIELD"
    )


def point_config(spec: SweepSpec, values: Sequence[Any]) -> Any:
    """The batch configuration (:class:`gcs.batch.BatchConfig`) of one grid point.

    The axes' values are written into a copy of the base mapping and the scenario is built
    once from it, so every value is checked exactly as a scenario file's (one-line error).
    """
    from gcs.batch import BatchConfig

    mapping = _plain(spec.base)
    vehicle_model = spec.vehicle_model
    vessel_sets: list[tuple[str | None, str, Any]] = []
    for axis, value in zip(spec.axes, values, strict=True):
        parts = axis.name.split(".")
        if axis.name == "vehicle_model":
            vehicle_model = value
        elif parts[0] == "vessels":
            vessel_sets.append((parts[1] if len(parts) == 3 else None, parts[-1], value))
        elif len(parts) == 1:
            mapping[parts[0]] = value
        else:
            section = mapping.setdefault(parts[0], {})
            if not isinstance(section, dict):
                raise ScenarioError(f"{parts[0]} must be a table")
            section[parts[1]] = value
    if "name" not in mapping and "case" not in mapping and spec.base_name is not None:
        mapping["name"] = spec.base_name
    scenario = scenario_from_mapping(mapping)
    if vessel_sets:
        vessels = [_plain(asdict(v)) for v in scenario.vessels]
        for vessel_id, key, value in vessel_sets:
            for v in vessels:
                if vessel_id is None or str(v["id"]) == vessel_id:
                    v[key] = value
        mapping["vessels"] = vessels
        mapping.pop("case", None)  # the vessels are now explicit; keep the case's name
        mapping.setdefault("name", scenario.name)
        scenario = scenario_from_mapping(mapping)
    if vehicle_model not in _VEHICLE_MODELS:
        raise ScenarioError("vehicle_model must be 'unicycle' or 'multirotor'")
    return BatchConfig(scenario=scenario, seeds=spec.seeds, vehicle_model=vehicle_model)


def validate(spec: SweepSpec) -> list[Any]:
    """Check every axis name and value, then every grid point; return the configurations.

    Each value is first tried alone on the base (the error names its axis), then each
    combination (the error names the grid point).
    """
    try:
        base = scenario_from_mapping(_plain(spec.base))
    except ScenarioError as exc:
        raise SweepError(f"scenario: {exc}") from None
    for axis in spec.axes:
        check_axis_name(axis.name, base)
    size = math.prod(len(a.values) for a in spec.axes)
    if size > MAX_GRID_POINTS:
        raise SweepError(f"axes: {size} grid points, more than {MAX_GRID_POINTS}")
    for axis in spec.axes:
        single = replace(spec, axes=(axis,))
        for value in axis.values:
            try:
                point_config(single, (value,))
            except (ScenarioError, ValueError, TypeError) as exc:
                raise SweepError(
                    f"axis '{_shown(axis.name)}': value {_text(value)}: {exc}"
                ) from None
    configs = []
    for values in grid_points(spec.axes):
        try:
            configs.append(point_config(spec, values))
        except (ScenarioError, ValueError, TypeError) as exc:
            label = ", ".join(
                f"{a.name}={_text(v)}" for a, v in zip(spec.axes, values, strict=True)
            )
            raise SweepError(f"grid point {label}: {exc}") from None
    return configs


def parse_sweep(data: Mapping[str, Any], base_dir: Path | None = None) -> SweepSpec:
    """A :class:`SweepSpec` from a sweep file's mapping (see docs/sweeps.md)."""
    for key in data:
        if key not in _TOP_KEYS:
            raise SweepError(f"unknown key '{key}' (a sweep file has [sweep], [scenario], [axes])")
    sweep = data.get("sweep", {})
    if not isinstance(sweep, Mapping):
        raise SweepError("sweep must be a table")
    for key in sweep:
        if key not in _SWEEP_KEYS:
            raise SweepError(f"unknown key 'sweep.{key}' (known: {', '.join(_SWEEP_KEYS)})")
    inline = data.get("scenario")
    path = sweep.get("scenario")
    base_name: str | None = None
    if inline is not None and path is not None:
        raise SweepError("give either sweep.scenario (a file) or a [scenario] table, not both")
    if path is not None:
        if not isinstance(path, str):
            raise SweepError("sweep.scenario must be a path (string)")
        file = Path(path)
        if not file.is_absolute() and base_dir is not None:
            file = base_dir / file
        try:
            with file.open("rb") as fh:
                base: Mapping[str, Any] = tomllib.load(fh)
        except FileNotFoundError:
            raise SweepError(f"sweep.scenario: file not found: {file}") from None
        except tomllib.TOMLDecodeError as exc:
            raise SweepError(f"sweep.scenario: {file}: invalid TOML: {exc}") from None
        base_name = file.stem
    else:
        base = inline if inline is not None else {}
        if not isinstance(base, Mapping):
            raise SweepError("scenario must be a table")
    axes_table = data.get("axes")
    if not isinstance(axes_table, Mapping):
        raise SweepError("axes: a table of axes is required ([axes] name = [values])")
    axes = tuple(Axis(name=n, values=tuple(v)) for n, v in _flatten_axes(axes_table, ""))
    kwargs = {k: sweep[k] for k in ("seeds", "chunk_seeds", "vehicle_model") if k in sweep}
    return SweepSpec(base=base, axes=axes, base_name=base_name, **kwargs)


def load_sweep(path: str | Path) -> SweepSpec:
    """Read a sweep TOML file (one-line :class:`SweepError` on any problem)."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise SweepError(f"sweep file not found: {p}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{p}: invalid TOML: {exc}") from None
    return parse_sweep(data, p.parent)


def _flatten_axes(table: Mapping[str, Any], prefix: str) -> Iterable[tuple[str, list[Any]]]:
    """``[axes] sensor.sigma_m = […]`` (a nested table) and ``"sensor.sigma_m" = […]`` alike."""
    for key, value in table.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            yield from _flatten_axes(value, name + ".")
        elif isinstance(value, list):
            yield name, value
        else:
            raise SweepError(f"axis '{_shown(name)}': needs a list of values, got {_text(value)}")


def _plain(value: Any) -> Any:
    """A deep copy with tuples as lists and mappings as dicts (a TOML-like mapping)."""
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def _shown(name: str) -> str:
    """An axis name for a one-line message (control characters escaped)."""
    return name if name.isprintable() else json.dumps(name)[1:-1]


def _text(value: Any) -> str:
    """A value as written in TOML/JSON (``5.0``, ``"ring"``, ``[1, 2]``)."""
    try:
        return json.dumps(value)
    except (TypeError, ValueError):
        return repr(value)


# --- one work unit (runs anywhere: local pool or Dask worker) --------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class UnitResult:
    """Per-seed figures of one work unit, arrays of shape (seeds in the unit,) unless noted.

    NaN stands for "no value" (a window with no sample, N = 1 for pair metrics).
    """

    point: int
    seed_start: int
    seed_stop: int
    rmse_t50_200_m: FloatArray
    rmse_squared_series_m2: FloatArray  # (seeds, T): each seed's RMSE(t)²
    final_rmse_m: FloatArray
    diverged: FloatArray  # 0 / 1
    targets_inside_fraction: FloatArray
    path_error_m: FloatArray
    phase_error_deg: FloatArray
    max_surge_mps: FloatArray
    min_separation_m: FloatArray
    window: FloatArray  # (T,) 1 where 50 <= t <= 200 s


def run_unit(config: Any, point: int, seed_start: int, seed_stop: int) -> UnitResult:
    """Fly seeds ``seed_start … seed_stop − 1`` of ``config`` and reduce each seed's run.

    Seed s draws its vessels and sensor noise from s alone (``gcs.batch``: vessels from
    ``default_rng([s, 2])``, the sensor from ``sensor_rngs(s)``), as ``batch`` and
    ``hullwatch-sim --seed s`` do; the other seeds of the unit do not change its numbers.
    Each seed's figures are :func:`gcs.metrics.compute_run_metrics` of that seed alone.
    """
    from gcs.batch import _fly, _Plan, _split_runs

    rows = tuple((0, s) for s in range(seed_start, seed_stop))
    chunk = replace(config, seeds=len(rows))
    (run,) = _split_runs(_Plan(configs=(chunk,), rows=rows), _fly((chunk,), rows, None))
    per_seed = [_seed_run(run, i) for i in range(run.seeds)]
    metrics = [compute_run_metrics(r) for r in per_seed]

    def column(get: Callable[[dict[str, Any]], Any]) -> FloatArray:
        return np.array([math.nan if get(m) is None else get(m) for m in metrics], np.float64)

    t = run.t_s
    window = (t <= 200.0 + 1e-6) & (t >= 50.0 - 1e-6)
    return UnitResult(
        point=point,
        seed_start=seed_start,
        seed_stop=seed_stop,
        rmse_t50_200_m=column(lambda m: m["position_rmse_m"]["t50_200"]),
        rmse_squared_series_m2=np.stack([rmse_series(r) ** 2 for r in per_seed]),
        final_rmse_m=column(lambda m: m["final_position_rmse_m"]),
        diverged=column(lambda m: m["diverged_runs"]),
        targets_inside_fraction=column(lambda m: m["targets_inside_fraction"]),
        path_error_m=column(lambda m: m["path_error_m"]["t50_200"]),
        phase_error_deg=column(lambda m: m["phase_error_deg"]["t50_200"]),
        max_surge_mps=column(lambda m: m["max_surge_mps"]),
        min_separation_m=column(lambda m: m["min_separation_m"]),
        window=window.astype(np.float64),
    )


def _seed_run(run: RunData, i: int) -> RunData:
    """Seed ``i`` of ``run`` as a run of its own."""
    per_seed = {
        f.name: getattr(run, f.name)[i : i + 1]
        for f in fields(RunData)
        if isinstance(getattr(run, f.name), np.ndarray) and f.name not in ("t_s", "u_min", "u_max")
    }
    return replace(run, seeds=1, **per_seed)


# --- one grid point's row (pure) -------------------------------------------------------------


def _point_metrics(results: Sequence[UnitResult]) -> dict[str, Any]:
    """Join a grid point's units (in seed order) into its table columns."""
    ordered = sorted(results, key=lambda r: r.seed_start)

    def cat(name: str) -> FloatArray:
        return np.concatenate([getattr(r, name) for r in ordered])

    def stat(values: FloatArray, how: Callable[[FloatArray], Any]) -> float | None:
        finite = values[np.isfinite(values)]
        return float(how(finite)) if finite.size else None

    rmse = cat("rmse_t50_200_m")
    window = ordered[0].window > 0
    pooled_series = np.sqrt(np.mean(np.concatenate([r.rmse_squared_series_m2 for r in ordered]), 0))
    return {
        "seeds": int(rmse.size),
        "rmse_t50_200_mean_m": stat(rmse, np.mean),
        "rmse_t50_200_median_m": stat(rmse, np.median),
        "rmse_t50_200_p05_m": stat(rmse, lambda x: np.percentile(x, 5.0)),
        "rmse_t50_200_p95_m": stat(rmse, lambda x: np.percentile(x, 95.0)),
        "rmse_t50_200_pooled_m": (
            float(np.mean(pooled_series[window])) if np.any(window) else None
        ),
        "final_rmse_mean_m": stat(cat("final_rmse_m"), np.mean),
        "diverged_runs": int(np.sum(cat("diverged"))),
        "targets_inside_fraction": stat(cat("targets_inside_fraction"), np.mean),
        "path_error_mean_m": stat(cat("path_error_m"), np.mean),
        "phase_error_mean_deg": stat(cat("phase_error_deg"), np.mean),
        "max_surge_mps": stat(cat("max_surge_mps"), np.max),
        "min_separation_m": stat(cat("min_separation_m"), np.min),
    }


METRIC_COLUMNS = (
    "seeds",
    "rmse_t50_200_mean_m",
    "rmse_t50_200_median_m",
    "rmse_t50_200_p05_m",
    "rmse_t50_200_p95_m",
    "rmse_t50_200_pooled_m",
    "final_rmse_mean_m",
    "diverged_runs",
    "targets_inside_fraction",
    "path_error_mean_m",
    "phase_error_mean_deg",
    "max_surge_mps",
    "min_separation_m",
)


def sweep_rows(spec: SweepSpec, results: Sequence[UnitResult]) -> list[dict[str, Any]]:
    """One row per grid point (grid order): ``point``, the axis values, then the metrics."""
    by_point: dict[int, list[UnitResult]] = {}
    for r in results:
        by_point.setdefault(r.point, []).append(r)
    rows = []
    for p, values in enumerate(grid_points(spec.axes)):
        row: dict[str, Any] = {"point": p}
        row.update({a.name: v for a, v in zip(spec.axes, values, strict=True)})
        row.update(_point_metrics(by_point[p]))
        rows.append(row)
    return rows


# --- runners (imperative shell) --------------------------------------------------------------


def run_sweep(
    spec: SweepSpec,
    *,
    workers: int = 1,
    scheduler: str | None = None,
    progress: ProgressCallback | None = None,
) -> tuple[list[dict[str, Any]], float]:
    """Validate, fly every work unit and return (rows, wall time in s).

    ``scheduler``: a Dask scheduler address (``tcp://HOST:PORT``); else a local pool of
    ``workers`` processes (in this process when 1; a script calling this with more needs the
    ``if __name__ == "__main__":`` guard, the pool's children import its main module). Raises
    :class:`SweepError` on bad input, :class:`ClusterError` when the cluster fails.
    """
    configs = validate(spec)
    units = work_units(len(configs), spec.seeds, spec.chunk_seeds)
    t0 = time.perf_counter()
    if scheduler is not None:
        results = _run_dask(scheduler, configs, units, progress)
    else:
        results = _run_local(configs, units, workers, progress)
    return sweep_rows(spec, results), time.perf_counter() - t0


def _run_local(
    configs: Sequence[Any],
    units: Sequence[WorkUnit],
    workers: int,
    progress: ProgressCallback | None,
) -> list[UnitResult]:
    total = len(units)
    results: list[UnitResult] = []
    if workers <= 1:
        for u in units:
            results.append(run_unit(configs[u.point], u.point, u.seed_start, u.seed_stop))
            if progress is not None:
                progress(len(results), total)
        return results
    # forkserver: the children start clean (no copy of the progress bar's thread).
    method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context(method))
    try:
        pending: set[Future[UnitResult]] = {
            pool.submit(run_unit, configs[u.point], u.point, u.seed_start, u.seed_stop)
            for u in units
        }
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                results.append(f.result())
                if progress is not None:
                    progress(len(results), total)
    finally:  # on an error or Ctrl-C, drop the units not started yet
        pool.shutdown(wait=True, cancel_futures=True)
    return results


#: How long ``--scheduler`` tries to reach the scheduler before giving up [s].
CONNECT_TIMEOUT_S = 10.0


class ClusterError(RuntimeError):
    """The Dask cluster could not be reached or lost the work (one line)."""


def _run_dask(
    address: str,
    configs: Sequence[Any],
    units: Sequence[WorkUnit],
    progress: ProgressCallback | None,
) -> list[UnitResult]:
    try:
        distributed: Any = importlib.import_module("distributed")
    except ImportError:
        raise ClusterError(
            "--scheduler needs Dask distributed: pip install 'hullwatch[cluster]'"
        ) from None
    try:
        client = distributed.Client(address, timeout=f"{CONNECT_TIMEOUT_S}s", set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise ClusterError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
    token = uuid.uuid4().hex[:12]
    total = len(units)
    results: list[UnitResult] = []
    try:
        futures = [
            client.submit(
                run_unit,
                configs[u.point],
                u.point,
                u.seed_start,
                u.seed_stop,
                key=f"hullwatch-sweep-{token}-{i}",
                pure=False,
            )
            for i, u in enumerate(units)
        ]
        for future in distributed.as_completed(futures, loop=client.loop):
            try:
                results.append(future.result())
            except distributed.KilledWorker as exc:
                raise ClusterError(f"a work unit killed its workers repeatedly: {exc}") from None
            except Exception as exc:  # raised on a worker, e.g. hullwatch not installed there
                raise ClusterError(
                    f"a work unit failed on the cluster: {_root_cause(exc)} (every worker needs "
                    "hullwatch and the same package versions as this machine: docs/sweeps.md)"
                ) from None
            if progress is not None:
                progress(len(results), total)
    finally:
        client.close()
    return results


def _root_cause(exc: BaseException) -> str:
    """``Type: message`` of the innermost cause, on one line (at most 200 characters)."""
    while exc.__cause__ is not None:
        exc = exc.__cause__
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}"[:200]


# --- outputs ---------------------------------------------------------------------------------


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        return value
    return _text(value)


def write_table(
    out_dir: Path, spec: SweepSpec, rows: Sequence[dict[str, Any]], wall_s: float
) -> list[Path]:
    """``sweep.csv`` (one row per grid point; floats as ``repr``) and ``sweep.json``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    columns = ["point", *(a.name for a in spec.axes), *METRIC_COLUMNS]
    csv_path = out_dir / "sweep.csv"
    with csv_path.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(columns)
        for row in rows:
            writer.writerow([_cell(row[c]) for c in columns])
    document = {
        "axes": [{"name": a.name, "values": list(a.values)} for a in spec.axes],
        "seeds": spec.seeds,
        "chunk_seeds": spec.chunk_seeds,
        "vehicle_model": spec.vehicle_model,
        "base": _plain(spec.base),
        "rows": list(rows),
        "wall_s": float(wall_s),
    }
    json_path = out_dir / "sweep.json"
    json_path.write_text(json.dumps(document, indent=2, allow_nan=False) + "\n")
    return [csv_path, json_path]


def write_figures(out_dir: Path, spec: SweepSpec, rows: Sequence[dict[str, Any]]) -> list[Path]:
    """Per axis A: mean RMSE [50, 200] s against A, one line per value of the next axis
    (other axes averaged); ``sweep-rmse-vs-<axis>.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gcs.figures import FIGURE_DPI, FIGURE_SIZE_IN

    written = []
    for i, axis in enumerate(spec.axes):
        other = spec.axes[(i + 1) % len(spec.axes)] if len(spec.axes) > 1 else None
        numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in axis.values)
        xs = list(axis.values) if numeric else list(range(len(axis.values)))
        figure, ax = plt.subplots(figsize=FIGURE_SIZE_IN, dpi=FIGURE_DPI)
        lines = other.values if other is not None else (None,)
        for line in lines:
            ys = []
            for v in axis.values:
                picked = [
                    r["rmse_t50_200_mean_m"]
                    for r in rows
                    if r[axis.name] == v and (other is None or r[other.name] == line)
                ]
                finite = [y for y in picked if y is not None]
                ys.append(float(np.mean(finite)) if finite else math.nan)
            label = axis.name if other is None else f"{other.name} = {_text(line)}"
            ax.plot(xs, ys, marker="o", label=label)
        if not numeric:
            ax.set_xticks(xs, [_text(v) for v in axis.values])
        ax.set_xlabel(axis.name)
        ax.set_ylabel("RMSE 50–200 s, mean over seeds [m]")
        rest = [a.name for a in spec.axes if a is not axis and a is not other]
        title = f"RMSE against {axis.name}"
        if rest:
            title += f" (mean over {', '.join(rest)})"
        ax.set_title(title)
        ax.grid(True, alpha=0.3)
        ax.legend()
        path = out_dir / f"sweep-rmse-vs-{axis.name.replace('.', '_')}.png"
        try:
            figure.savefig(path, dpi=FIGURE_DPI, format="png")
        finally:
            plt.close(figure)
        written.append(path)
    return written


# --- command line ----------------------------------------------------------------------------


def register(subparsers: Any) -> None:
    """Add the ``sweep`` subcommand."""
    p = subparsers.add_parser(
        "sweep",
        help="batches over a grid of scenario parameters (local pool or a Dask cluster)",
        description="Run one batch per grid point of SWEEP's axes (the cartesian product) and "
        "write sweep.csv, sweep.json and RMSE figures. Work units (grid point, seed chunk) run "
        "in a local process pool, or on a Dask cluster with --scheduler; the table is the same "
        "bit for bit either way. Format: docs/sweeps.md.",
        epilog=cli_values.examples(
            "hullwatch-gcs sweep examples/sweep-sigma-interval.toml --seeds 10",
            "hullwatch-gcs sweep examples/sweep-sigma-interval.toml --scheduler tcp://10.0.0.5:8786",
        ),
    )
    p.add_argument("sweep", type=Path, metavar="SWEEP", help="sweep TOML file")
    p.add_argument("--out", type=Path, metavar="DIR", help="output folder (default runs/sweep-…)")
    p.add_argument(
        "--workers",
        type=cli_values.integer_in(1),
        default=min(2, os.cpu_count() or 1),
        metavar="N",
        help="local processes when no --scheduler",
    )
    p.add_argument(
        "--scheduler",
        metavar="tcp://HOST:PORT",
        help="run the units on this Dask scheduler's workers (needs hullwatch[cluster])",
    )
    p.add_argument("--seeds", type=cli_values.integer_in(1), metavar="S", help="override seeds")
    p.add_argument(
        "--chunk-seeds", type=cli_values.integer_in(1), metavar="K", help="seeds per work unit"
    )
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_sweep)


def cmd_sweep(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    console = Console(stderr=True)
    try:
        spec = load_sweep(args.sweep)
        if args.seeds is not None:
            spec = replace(spec, seeds=args.seeds)
        if args.chunk_seeds is not None:
            spec = replace(spec, chunk_seeds=args.chunk_seeds)
        n_points = len(validate(spec))
    except SweepError as exc:
        print(f"hullwatch-gcs sweep: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    out_dir: Path = args.out or Path("runs") / datetime.now().strftime("sweep-%Y%m%d-%H%M%S")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(
            f"hullwatch-gcs sweep: error: cannot create {out_dir}: {exc.strerror}", file=sys.stderr
        )
        return EXIT_FAILURE
    n_units = len(work_units(n_points, spec.seeds, spec.chunk_seeds))
    where = args.scheduler or f"{args.workers} local process(es)"
    console.print(
        f"[bold]hullwatch sweep[/]: {n_points} grid point(s) × {spec.seeds} seeds = {n_units} "
        f"unit(s) of ≤ {spec.chunk_seeds} seeds on {where} → {out_dir}"
    )
    with Progress(
        TextColumn("sweep"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("units"),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
        console=console,
        disable=bool(args.no_progress),
    ) as bar:
        task = bar.add_task("sweep", total=n_units)
        try:
            rows, wall_s = run_sweep(
                spec,
                workers=args.workers,
                scheduler=args.scheduler,
                progress=lambda done, total: bar.update(task, completed=done),
            )
        except SweepError as exc:  # pragma: no cover - validated above
            print(f"hullwatch-gcs sweep: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
        except ClusterError as exc:
            print(f"hullwatch-gcs sweep: error: {exc}", file=sys.stderr)
            return EXIT_FAILURE
    written = write_table(out_dir, spec, rows, wall_s)
    if not args.no_figures:
        written += write_figures(out_dir, spec, rows)
    console.print(f"simulation {wall_s:.1f} s wall; wrote {len(written)} files to {out_dir}")
    return EXIT_OK
