"""Test-suite settings: Hypothesis profiles (dev: quick; ci: more examples, no deadline)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

settings.register_profile("dev", max_examples=50, deadline=None)
settings.register_profile(
    "ci",
    max_examples=100,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    print_blob=True,
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "dev"))


_TESTS = Path(__file__).resolve().parent
_FOLDER_MARKERS = {
    "integration": "integration",
    "sitl": "sitl",
    "slow": "slow",
    "autopilots": "autopilot",
    "faults": "faults",
}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Every test under tests/integration, tests/sitl, tests/slow, tests/faults carries its
    folder's marker (tests/sitl/autopilots: sitl and autopilot), so the CI stages (-m) split by
    folder even where a file forgot its pytestmark."""
    for item in items:
        try:  # folders below tests/ only: a checkout under ~/sitl/ must not mark every test
            parts = item.path.relative_to(_TESTS).parts[:-1]
        except ValueError:
            continue
        for folder, marker in _FOLDER_MARKERS.items():
            if folder in parts:
                item.add_marker(getattr(pytest.mark, marker))
