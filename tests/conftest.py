"""Test-suite settings: Hypothesis profiles (dev: quick; ci: more examples, no deadline)."""

from __future__ import annotations

import os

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


_FOLDER_MARKERS = {"integration": "integration", "sitl": "sitl", "slow": "slow"}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Every test under tests/integration, tests/sitl, tests/slow carries its folder's marker,
    so the CI stages (-m) split by folder even where a file forgot its pytestmark."""
    for item in items:
        parts = item.path.parts
        for folder, marker in _FOLDER_MARKERS.items():
            if folder in parts and "tests" in parts:
                item.add_marker(getattr(pytest.mark, marker))
