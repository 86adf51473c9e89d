"""The monitor's top view: vessels, estimates with 2σ ellipses, circles, UAVs and their slots.

:func:`scene` is pure: from the simulator's truth and the companions' status bodies it gives
what to draw, in the fleet frame (north up, east right). :func:`write_png` draws a scene with
matplotlib's Agg backend (no display needed) and replaces the file atomically, so a viewer
never reads half a PNG. The monitor calls it once a second with ``--plot FILE.png``.

A 2σ ellipse comes from the horizontal position covariance P = [[P_nn, P_ne], [P_ne, P_ee]]
the companions publish: its half-axes are 2·√λ for P's eigenvalues λ, along the eigenvectors.
A UAV's slot is its point on the circle, centre + r·[cos(γ + γ₀), sin(γ + γ₀)] (eq. 9, with
its own γ and slot γ₀).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["Ellipse", "Scene", "ellipse_2sigma", "scene", "write_png"]


@dataclass(frozen=True, slots=True)
class Ellipse:
    """A 2σ ellipse in the NE plane: centre, half-axes (m) and the major axis' angle from north
    towards east (rad)."""

    north_m: float
    east_m: float
    major_m: float
    minor_m: float
    angle_rad: float


@dataclass(frozen=True, slots=True)
class Scene:
    """Everything a top view draws; positions are (north_m, east_m)."""

    t_s: float | None
    vessels: dict[int, tuple[float, float]]
    estimates: list[tuple[int, int, Ellipse]]  # (sysid, vessel id, ellipse)
    circles: dict[int, tuple[float, float, float]]  # sysid → (north, east, radius)
    uavs: dict[int, tuple[float, float]]
    slots: dict[int, tuple[float, float]]


def ellipse_2sigma(north_m: float, east_m: float, cov_ne_m2: Sequence[float]) -> Ellipse | None:
    """The 2σ ellipse of [P_nn, P_ne, P_ee] at (north, east); None if P is not a finite
    positive semi-definite matrix."""
    if len(cov_ne_m2) != 3:
        return None
    nn, ne, ee = (float(x) for x in cov_ne_m2)
    P = np.array([[nn, ne], [ne, ee]])
    if not np.isfinite(P).all():
        return None
    values, vectors = np.linalg.eigh(P)
    if values[0] < -1e-9 * max(1.0, abs(values[1])):
        return None
    values = np.maximum(values, 0.0)
    major = vectors[:, 1]
    return Ellipse(
        north_m=north_m,
        east_m=east_m,
        major_m=2.0 * math.sqrt(values[1]),
        minor_m=2.0 * math.sqrt(values[0]),
        angle_rad=math.atan2(major[1], major[0]),
    )


def _pair(value: Any) -> tuple[float, float] | None:
    if not isinstance(value, list | tuple) or len(value) < 2:
        return None
    try:
        n, e = float(value[0]), float(value[1])
    except (TypeError, ValueError):
        return None
    return (n, e) if math.isfinite(n) and math.isfinite(e) else None


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def scene(
    statuses: Mapping[int, Mapping[str, Any]],
    *,
    truth_t_s: float | None = None,
    truth_vessels: Mapping[int, Sequence[float]] | None = None,
    truth_uavs: Mapping[int, Sequence[float]] | None = None,
) -> Scene:
    """What to draw from the companions' status bodies and (optionally) the simulator's truth.

    UAV positions come from the truth when there is one, else from each companion's status.
    Malformed fields are skipped (the monitor draws whatever it can).
    """
    vessels = {i: p for i, v in (truth_vessels or {}).items() if (p := _pair(list(v))) is not None}
    uavs = {s: p for s, v in (truth_uavs or {}).items() if (p := _pair(list(v))) is not None}
    estimates: list[tuple[int, int, Ellipse]] = []
    circles: dict[int, tuple[float, float, float]] = {}
    slots: dict[int, tuple[float, float]] = {}
    for sysid in sorted(statuses):
        body = statuses[sysid]
        if sysid not in uavs and (p := _pair(body.get("position_ned_m"))) is not None:
            uavs[sysid] = p
        centre, radius = _pair(body.get("centre_ned_m")), _number(body.get("radius_m"))
        if centre is not None and radius is not None and radius >= 0.0:
            circles[sysid] = (centre[0], centre[1], radius)
            gamma, slot = _number(body.get("gamma_rad")), _number(body.get("slot_rad"))
            if gamma is not None and slot is not None:
                phase = gamma + slot
                slots[sysid] = (
                    centre[0] + radius * math.cos(phase),
                    centre[1] + radius * math.sin(phase),
                )
        raw = body.get("estimates")
        for est in raw if isinstance(raw, list) else []:
            if not isinstance(est, Mapping) or not isinstance(est.get("id"), int):
                continue
            p = _pair(est.get("position_ned_m"))
            cov = est.get("covariance_ne_m2")
            if p is None or not isinstance(cov, list):
                continue
            try:
                e = ellipse_2sigma(p[0], p[1], cov)
            except (TypeError, ValueError):
                continue
            if e is not None:
                estimates.append((sysid, int(est["id"]), e))
    return Scene(truth_t_s, vessels, estimates, circles, uavs, slots)


def write_png(view: Scene, path: Path, *, title: str = "Hullwatch") -> None:
    """Draw ``view`` (east right, north up, equal axes) and replace ``path`` atomically."""
    from matplotlib.figure import Figure  # plotting is the GCS extra's; imported on use
    from matplotlib.patches import Circle
    from matplotlib.patches import Ellipse as EllipsePatch

    fig = Figure(figsize=(7.0, 7.0), dpi=100)
    ax = fig.add_subplot()
    colours = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown"]

    def colour(sysid: int) -> str:
        return colours[(sysid - 1) % len(colours)]

    for sysid, (n, e, r) in view.circles.items():
        ax.add_patch(Circle((e, n), r, fill=False, ls="--", lw=0.8, color=colour(sysid)))
    for sysid, _tid, el in view.estimates:
        # matplotlib's angle: counter-clockwise from +x (east); ours: from north towards east.
        ax.add_patch(
            EllipsePatch(
                (el.east_m, el.north_m),
                2.0 * el.major_m,
                2.0 * el.minor_m,
                angle=math.degrees(math.pi / 2 - el.angle_rad),
                fill=False,
                lw=0.8,
                color=colour(sysid),
            )
        )
        ax.plot(el.east_m, el.north_m, "+", color=colour(sysid), ms=6)
    for tid, (n, e) in view.vessels.items():
        ax.plot(e, n, "s", color="black", ms=6)
        ax.annotate(f"V{tid}", (e, n), textcoords="offset points", xytext=(4, 4), fontsize=8)
    for sysid, (n, e) in view.uavs.items():
        ax.plot(e, n, "^", color=colour(sysid), ms=9)
        ax.annotate(f"UAV {sysid}", (e, n), textcoords="offset points", xytext=(5, -10),
                    fontsize=8, color=colour(sysid))  # fmt: skip
    for sysid, (n, e) in view.slots.items():
        ax.plot(e, n, "o", mfc="none", color=colour(sysid), ms=10)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    when = f"t = {view.t_s:.1f} s" if view.t_s is not None else "no truth"
    ax.set_title(f"{title}: {when}  (■ vessel, + estimate with 2σ, ▲ UAV, ○ slot)", fontsize=9)
    ax.grid(True, lw=0.3)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    fig.savefig(tmp, format="png")
    os.replace(tmp, path)
