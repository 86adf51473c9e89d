"""Scenario ↔ TOML text: the default scenario written out as a commented file, and a check
that reports every error of a scenario file, one line each (pure: text in, text out).

:func:`scenario_toml` writes any :class:`~estimator.core.scenario.Scenario` as TOML that
:func:`~estimator.core.scenario.scenario_from_mapping` reads back to the same scenario; each
table carries its meaning (the dataclass's summary) and each key its unit and, for a choice,
the values allowed. :func:`check_scenario_text` returns the problems of a file's text.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Mapping
from dataclasses import fields, is_dataclass
from typing import Any

from estimator.core.presets import preset_names
from estimator.core.scenario import Scenario, ScenarioError, scenario_from_mapping

__all__ = ["check_scenario_text", "scenario_toml"]

_UNITS = (
    ("_rad_s", "rad/s"),
    ("_mps2", "m/s²"),
    ("_mps", "m/s"),
    ("_deg", "degrees"),
    ("_rad", "rad"),
    ("_unix_s", "Unix seconds"),
    ("_m", "m"),
    ("_s", "s"),
)

_TOP_COMMENTS = {
    "name": "the scenario's name (records and figures)",
    "fleet": "fleet name: the Zenoh key prefix hullwatch/<fleet>/…; 1-32 of A-Z a-z 0-9 _ -",
    "epoch_unix_s": "fleet time 0 as a Unix time",
    "duration_s": "seconds of fleet time of a run",
    "dt_s": "filter and control step",
    "trackers": "number of UAVs N",
    "initial_state": "where the trackers start",
}


def _value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string
    if isinstance(value, tuple | list):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {type(value).__name__}")  # pragma: no cover


def _choices(annotation: str) -> str | None:
    text = annotation.replace(" ", "")
    if text == "InitialState":
        text = "Literal['paper','paper_safe']"
    if not text.startswith("Literal["):
        return None
    return " | ".join(v.strip("'\"") for v in text[len("Literal[") : -1].split(","))


def _comment(name: str, annotation: str) -> str:
    parts = []
    if name in _TOP_COMMENTS:
        parts.append(_TOP_COMMENTS[name])
    choices = _choices(annotation)
    if choices:
        parts.append(f"one of {choices}")
    unit = next((u for suffix, u in _UNITS if name.endswith(suffix)), None)
    if unit and "ned" not in name.split("_")[-1:]:
        parts.append(unit)
    return f"  # {'; '.join(parts)}" if parts else ""


def _summary(obj: Any) -> str:
    doc = (type(obj).__doc__ or "").strip().splitlines()
    return doc[0].strip() if doc else ""


def _keys(obj: Any) -> list[str]:
    lines = []
    for f in fields(obj):
        lines.append(f"{f.name} = {_value(getattr(obj, f.name))}{_comment(f.name, str(f.type))}")
    return lines


def scenario_toml(scenario: Scenario | None = None) -> str:
    """``scenario`` (default: the default scenario) as commented TOML that reads back to it."""
    sc = scenario if scenario is not None else Scenario()
    out = [
        "# Hullwatch scenario: every key with its default value (the paper's Section IV).",
        "# Keys left out keep these values; unknown keys are errors.",
        "# Check a file with: hullwatch-gcs scenario --check FILE",
        f"# A top-level preset = {' | '.join(json.dumps(n) for n in preset_names())} sets a named",
        "# estimation option set first (keys written in the file override it).",
        "",
    ]
    tables: list[tuple[str, Any]] = []
    arrays: list[tuple[str, tuple[Any, ...]]] = []
    for f in fields(sc):
        value = getattr(sc, f.name)
        if is_dataclass(value):
            tables.append((f.name, value))
        elif f.name in ("vessels", "tracker_states"):
            arrays.append((f.name, value))
        else:
            out.append(f"{f.name} = {_value(value)}{_comment(f.name, str(f.type))}")
    for name, table in tables:
        out += ["", f"# {_summary(table)}", f"[{name}]", *_keys(table)]
    for name, items in arrays:
        if not items:
            example = (
                "position_ned_m = [0.0, 0.0, -50.0]  # m, one table per tracker, sysid order"
                if name == "tracker_states"
                else "id = 1"
            )
            out += ["", f"# [[{name}]] (none: {_empty_meaning(name)})", f"# {example}"]
            continue
        out += ["", f"# {_summary(items[0])}"]
        for item in items:
            out += [f"[[{name}]]", *_keys(item)]
    return "\n".join(out) + "\n"


def _empty_meaning(name: str) -> str:
    if name == "tracker_states":
        return "initial_state gives the trackers' start"
    return "no vessels"  # pragma: no cover


def check_scenario_text(text: str) -> tuple[Scenario | None, list[str]]:
    """Every problem of a scenario file's text, one line each, and the scenario when none.

    The whole file is read first; when it fails, each top-level key and each key of a table is
    checked on its own, so that one mistake does not hide the next (a check that involves
    several keys gives the whole file's one line).
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        return None, [f"invalid TOML: {exc}"]
    try:
        return scenario_from_mapping(data), []
    except ScenarioError as exc:
        whole = str(exc)
    errors: list[str] = []
    base: dict[str, Any] = {k: data[k] for k in ("case", "preset") if k in data}

    def attempt(part: Mapping[str, Any]) -> None:
        try:
            scenario_from_mapping({**base, **part})
        except ScenarioError as exc:
            if str(exc) not in errors:
                errors.append(str(exc))

    for key, value in data.items():
        if key in base:
            continue
        if isinstance(value, Mapping) and value:
            for sub, item in value.items():
                attempt({key: {sub: item}})
        else:
            attempt({key: value})
    return None, errors or [whole]
