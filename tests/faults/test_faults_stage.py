"""The faults stage collects this folder: a marker check, so a stage that silently collects
nothing (pytest exit 5) is told apart from a folder that lost its marker."""

from __future__ import annotations

import pytest


def test_this_folder_carries_the_faults_marker(request: pytest.FixtureRequest) -> None:
    assert request.node.get_closest_marker("faults") is not None
