"""Named estimation option sets: ``preset = NAME`` in a scenario, ``--filter NAME`` in a batch.

Pure data: each preset is a TOML-like mapping of scenario tables to the keys it sets (keys it
leaves out keep the scenario's values; keys written in the scenario file after it override
it). :func:`estimator.core.scenario.apply_preset` checks and applies one. The measurements
behind ``best`` are in docs/results/estimation.md ("The best preset").
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

_PAPER_CONTROL = {"alpha_m": 10.0, "margin_sigma_gain": 0.0, "feasible_omega": False}

#: preset name → {table: {key: value}}.
PRESETS: Mapping[str, Mapping[str, Mapping[str, Any]]] = MappingProxyType(
    {
        # Algorithm 1 as published: 6-state model, q̃ = 0.05², one EKF linearisation.
        "paper": {
            "filter": {"target_model": "paper", "q_tilde": 0.05**2, "fusion": "paper",
                       "iterations": 1},
            "control": _PAPER_CONTROL,
        },
        # Vessels on the surface (down = 0 known): the 4-state planar model.
        "surface": {
            "filter": {"target_model": "surface", "q_tilde": 0.05**2, "fusion": "paper",
                       "iterations": 1},
            "control": _PAPER_CONTROL,
        },
        # ≥ 30 % below "paper" for N ≥ 2 and consistent: surface model, hybrid consensus (one
        # round: the messages of today's wire), q̃ fitted to the vessels, a circle margin of
        # 40 m (ranges that see more of the horizontal), ω̄ kept flyable on the wider circle.
        "best": {
            "filter": {"target_model": "surface", "q_tilde": 2e-4, "fusion": "hybrid",
                       "iterations": 1},
            "control": {"alpha_m": 40.0, "margin_sigma_gain": 0.0, "feasible_omega": True},
        },
    }
)  # fmt: skip


def preset_names() -> tuple[str, ...]:
    """The presets' names, in the order of the help."""
    return tuple(PRESETS)
