"""The row of a fault case in ``docs/results/faults.{md,json}`` (``benchmarks/bench_faults.py``
and ``benchmarks/fault_cases_process.py`` both build them): the keys, their meaning, and a row
with every key (``None`` where a case has no value)."""

from __future__ import annotations

from typing import Final

#: key → meaning (and unit). A case returns a dict with these keys; ``bench_faults.py`` fills
#: ``baseline_rmse_m`` and ``rmse_ratio`` from its own fault-free run of the same seed when a
#: case leaves them ``None``.
FAULT_ROW_DOC: Final[dict[str, str]] = {
    "fault": "case name",
    "seed": "scenario seed (the fault-free run of the same seed is the baseline)",
    "rmse_m": "position RMSE over 50 <= t <= 200 s of the fault run, m",
    "baseline_rmse_m": "the same for the fault-free run of the same seed, m",
    "rmse_ratio": "rmse_m / baseline_rmse_m",
    "targets_inside_fraction": "share of samples (50-200 s) with every vessel inside the circle",
    "phase_error_deg": "mean |phase error| between adjacent trackers over 50-200 s, degrees",
    "min_separation_m": "smallest distance between two UAVs over the run, m",
    "messages_lost": "datagrams / chunks the fault dropped on the network (both directions)",
    "messages_rejected": "input the processes dropped as invalid (counted, not crashed)",
    "crashes": "processes dead before the end, with a non-zero exit or a Traceback in their log",
    "records_lost": "companion steps of the run missing from the records",
    "wall_s": "wall seconds of the case",
    "notes": "one line: what the fault did (counts of the product's own fallbacks)",
}

FAULT_ROW_KEYS: Final[tuple[str, ...]] = tuple(FAULT_ROW_DOC)


def empty_row(fault: str, seed: int) -> dict[str, object]:
    """A row with every key, ``None`` but ``fault`` and ``seed``."""
    row: dict[str, object] = dict.fromkeys(FAULT_ROW_KEYS)
    row["fault"], row["seed"] = fault, seed
    return row
