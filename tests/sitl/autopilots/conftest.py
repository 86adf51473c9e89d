"""Fixtures of the real-autopilot tests: a build per stack, or ONE skip reason.

The namespace is checked first (never start the binaries on a machine's real network), then the
build (env var, else ``<repo>/../shared/autopilots``), then, for PX4, that no other PX4 on this
machine holds the instance numbers the tests use.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import autopilot_kit as kit

from gcs.autopilots import AutopilotBuild

FLEET_SIZE = 2


@pytest.fixture(scope="session")
def private_network() -> None:
    problem = kit.network_namespace_problem()
    if problem is not None:
        pytest.skip(problem)


@pytest.fixture(scope="session")
def arducopter(private_network: None) -> AutopilotBuild:
    build = kit.arducopter_build()
    if isinstance(build, str):
        pytest.skip(build)
    return build


@pytest.fixture(scope="session")
def px4(private_network: None) -> AutopilotBuild:
    build = kit.px4_build()
    if isinstance(build, str):
        pytest.skip(build)
    problem = kit.px4_lock_problem(FLEET_SIZE)
    if problem is not None:
        pytest.skip(problem)
    return build
