"""Unit tests of the scenario: paper presets, initial states, parsing errors, graphs
(estimator.core.scenario)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from estimator.core.scenario import (
    GraphConfig,
    Scenario,
    ScenarioError,
    adjacency,
    initial_tracker_states,
    initialiser_params,
    load_scenario,
    paper_scenario,
    scenario_from_mapping,
    search_radius_flown_m,
    target_priors,
    tracker_params,
)
from gcs.batch import vessels_from_config
from vehicle_sim.core.vessel import vessel_state_at

S1 = math.sin(1.0)  # sin(0.01 · 100 s)


# --- the paper's vessels, eq. (18) and (19) -------------------------------------------------


def test_sync_vessels_at_100_s_by_hand() -> None:
    # eq. (18) at t = 100 s: [30 sin 1, 10, 0], [30 sin 1 + 10, 20, 0], [30 sin 1 − 10, 20, 0]
    pos, vel = vessel_state_at(vessels_from_config(paper_scenario("sync").vessels), 100.0)
    np.testing.assert_allclose(
        pos,
        [[30 * S1, 10.0, 0.0], [30 * S1 + 10, 20.0, 0.0], [30 * S1 - 10, 20.0, 0.0]],
        atol=1e-12,
    )
    c1 = 30 * 0.01 * math.cos(1.0)
    np.testing.assert_allclose(vel, [[c1, 0.1, 0.0]] * 3, atol=1e-12)


def test_spread_vessels_at_100_s_by_hand() -> None:
    # eq. (19) at t = 100 s: [30 sin 1, −10, 0], [20 sin 1 + 10, 25, 0], [−30 sin 1 − 10, 20, 0]
    scenario = paper_scenario("spread")
    assert scenario.name == "spread"
    pos, vel = vessel_state_at(vessels_from_config(scenario.vessels), 100.0)
    np.testing.assert_allclose(
        pos,
        [[30 * S1, -10.0, 0.0], [20 * S1 + 10, 25.0, 0.0], [-30 * S1 - 10, 20.0, 0.0]],
        atol=1e-12,
    )
    c = 0.01 * math.cos(1.0)
    np.testing.assert_allclose(
        vel, [[30 * c, -0.1, 0.0], [20 * c, 0.15, 0.0], [-30 * c, 0.1, 0.0]], atol=1e-12
    )
    # the default scenario is the spreading case
    pos_default, _ = vessel_state_at(vessels_from_config(Scenario().vessels), 100.0)
    np.testing.assert_array_equal(pos_default, pos)


def test_paper_defaults() -> None:
    s = paper_scenario("sync", trackers=2)
    assert (s.trackers, s.dt_s, s.duration_s, s.steps, s.measurement_every) == (
        2,
        0.1,
        200.0,
        2000,
        20,
    )
    assert s.sensor.sigma_m == 10.0
    mean, cov = target_priors(s)
    # the paper's q̂₀ with v_z = −0.1 (up) → v_down = +0.1
    np.testing.assert_array_equal(mean[2], [-10.0, 15.0, 0.0, 0.2, 0.2, 0.1])
    np.testing.assert_array_equal(cov[0], np.diag([100.0, 100.0, 100.0, 1.0, 1.0, 0.1]))
    surface = scenario_from_mapping({"filter": {"target_model": "surface"}})
    m4, c4 = target_priors(surface)
    np.testing.assert_array_equal(m4[1], [15.0, 10.0, 0.2, 0.2])
    np.testing.assert_array_equal(c4[1], np.diag([100.0, 100.0, 1.0, 1.0]))
    p = tracker_params(s)
    assert p.model.dim == 6 and p.k_c == 0.5 and p.k_gamma == 1.0 and p.alpha_m == 10.0
    np.testing.assert_array_equal(p.k_p, [0.5, 0.5, 0.5])
    np.testing.assert_array_equal(p.epsilon_body_m, [-1.0, -1.0, 0.0])
    with pytest.raises(ScenarioError, match="case"):
        paper_scenario("diverge")  # type: ignore[arg-type]


# --- initial states (docs/design.md §3) -----------------------------------------------------------


def test_initial_tracker_states_paper() -> None:
    pos, att, gam = initial_tracker_states(paper_scenario("spread", trackers=3))
    # p₀ = [x, y, h, φ, θ, ψ] with h up → down = −h
    np.testing.assert_array_equal(
        pos, [[55.0, -60.0, -25.0], [80.0, 35.0, 50.0], [-70.0, 75.0, 4.0]]
    )
    expected_att = [[math.pi, 0.0, 0.0], [-math.pi / 4, 0.0, math.pi / 2], [0.0, 0.0, 0.0]]
    np.testing.assert_allclose(att, np.array(expected_att))
    np.testing.assert_array_equal(gam, [5.49, 4.71, 4.0])


def test_initial_tracker_states_paper_safe() -> None:
    s = paper_scenario("spread", trackers=3)
    pos, att, gam = initial_tracker_states(s, "paper_safe")
    # height max(h, 10): 25, 10, 10 → down −25, −10, −10; φ = θ = 0; ψ kept
    np.testing.assert_array_equal(
        pos, [[55.0, -60.0, -25.0], [80.0, 35.0, -10.0], [-70.0, 75.0, -10.0]]
    )
    np.testing.assert_allclose(
        att, np.array([[0.0, 0.0, 0.0], [0.0, 0.0, math.pi / 2], [0.0, 0.0, 0.0]])
    )
    np.testing.assert_array_equal(gam, [5.49, 4.71, 4.0])
    safe = scenario_from_mapping({"initial_state": "paper_safe", "trackers": 2})
    pos2, _, _ = initial_tracker_states(safe)
    np.testing.assert_array_equal(pos2, pos[:2])


def test_initial_tracker_states_explicit_and_extra() -> None:
    s = scenario_from_mapping(
        {"trackers": 1, "tracker_states": [{"position_ned_m": [1, 2, -30], "gamma_rad": 0.5}]}
    )
    pos, att, gam = initial_tracker_states(s)
    np.testing.assert_array_equal(pos, [[1.0, 2.0, -30.0]])
    np.testing.assert_array_equal(att, [[0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(gam, [0.5])
    pos5, _, _ = initial_tracker_states(paper_scenario("sync", trackers=5))
    assert pos5.shape == (5, 3)
    np.testing.assert_allclose(np.hypot(pos5[3:, 0], pos5[3:, 1]), 90.0)  # beyond the paper's 3
    np.testing.assert_array_equal(pos5[3:, 2], -20.0)


# --- scenario_from_mapping errors: one line naming the key ---------------------------------

BAD: list[tuple[dict[str, Any], str]] = [
    ({"colour": "red"}, "colour"),
    ({"sensor": {"sigma": 10.0}}, "sensor.sigma"),
    ({"control": {"k_x": 1.0}}, "control.k_x"),
    ({"sensor": {"sigma_m": "10"}}, "sensor.sigma_m"),
    ({"trackers": 2.5}, "trackers"),
    ({"trackers": True}, "trackers"),
    ({"sensor": {"sigma_m": 0.0}}, "sensor.sigma_m"),
    ({"sensor": {"sigma_m": -3}}, "sensor.sigma_m"),
    ({"trackers": 0}, "trackers"),
    ({"dt_s": 0.0}, "dt_s"),
    ({"dt_s": -0.1}, "dt_s"),
    ({"sensor": {"interval_s": 0.05}}, "sensor.interval_s"),
    ({"sensor": {"interval_s": 0.25}}, "sensor.interval_s"),
    ({"filter": {"prior_mean_ned": [[0, 0, 0, 0, 0, 0]]}}, "filter.prior_mean_ned"),
    ({"filter": {"prior_mean_ned": [[0, 0, 0]] * 3}}, "filter.prior_mean_ned"),
    ({"sensor": 3}, "sensor"),
    ({"vessels": [{"id": 1, "bogus": 2}]}, "vessels.bogus"),
    ({"graph": {"kind": "edges", "edges": [[1, 7]]}}, "graph.edges"),
    ({"case": "diverge"}, "case"),
]


@pytest.mark.parametrize(("data", "key"), BAD, ids=[k for _, k in BAD])
def test_scenario_errors_name_the_key(data: dict[str, Any], key: str) -> None:
    with pytest.raises(ScenarioError) as info:
        scenario_from_mapping(data)
    message = str(info.value)
    assert "\n" not in message
    assert key in message


def test_measurement_interval_checked_against_a_changed_dt() -> None:
    ok = scenario_from_mapping({"dt_s": 0.5, "sensor": {"interval_s": 2.0}})
    assert ok.measurement_every == 4
    with pytest.raises(ScenarioError, match=r"sensor\.interval_s"):
        scenario_from_mapping({"dt_s": 3.0})


def test_epsilon_with_zero_first_component_is_a_scenario_error() -> None:
    with pytest.raises(ScenarioError, match=r"control\.epsilon_body_m"):
        scenario_from_mapping({"control": {"epsilon_body_m": [0.0, -1.0, 0.0]}})


def test_valid_mapping_overrides_and_case() -> None:
    s = scenario_from_mapping(
        {"case": "sync", "trackers": 2, "sensor": {"sigma_m": 5}, "graph": {"kind": "ring"}}
    )
    assert s.name == "sync" and s.trackers == 2 and s.sensor.sigma_m == 5.0
    assert s.sensor.interval_s == 2.0  # untouched keys keep the paper's values
    pos, _ = vessel_state_at(vessels_from_config(s.vessels), 100.0)
    assert pos[0, 1] == pytest.approx(10.0)  # sync: +0.1 t east


# --- load_scenario ---------------------------------------------------------------------------


def test_load_scenario_valid(tmp_path: Path) -> None:
    path = tmp_path / "harbour.toml"
    path.write_text(
        'trackers = 2\ninitial_state = "paper_safe"\n[sensor]\nsigma_m = 4.0\n'
        "[[vessels]]\nid = 1\noffset_ned_m = [1.0, 2.0, 0.0]\n"
        "[filter]\nprior_mean_ned = [[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]]\n",
        encoding="utf-8",
    )
    s = load_scenario(path)
    assert s.name == "harbour"  # the file's stem when no name or case is given
    assert s.trackers == 2 and s.sensor.sigma_m == 4.0 and len(s.vessels) == 1
    assert s.vessels[0].offset_ned_m == (1.0, 2.0, 0.0)
    assert s.initial_state == "paper_safe"


def test_load_scenario_invalid_toml_and_missing(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("trackers = = 3\n", encoding="utf-8")
    with pytest.raises(ScenarioError, match="invalid TOML") as info:
        load_scenario(bad)
    assert "\n" not in str(info.value)
    with pytest.raises(ScenarioError, match="not found"):
        load_scenario(tmp_path / "absent.toml")
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("[sensor]\nnoise = 1.0\n", encoding="utf-8")
    with pytest.raises(ScenarioError, match=r"sensor\.noise"):
        load_scenario(unknown)


# --- communication graphs --------------------------------------------------------------------


def _edges(adj: np.ndarray) -> set[tuple[int, int]]:
    return {(int(i), int(j)) for i, j in zip(*np.nonzero(np.triu(adj)), strict=True)}


def test_adjacency_graphs() -> None:
    complete = adjacency(GraphConfig(kind="complete"), 4)
    assert _edges(complete) == {(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)}
    assert _edges(adjacency(GraphConfig(kind="ring"), 4)) == {(0, 1), (1, 2), (2, 3), (0, 3)}
    assert _edges(adjacency(GraphConfig(kind="ring"), 2)) == {(0, 1)}
    assert _edges(adjacency(GraphConfig(kind="path"), 4)) == {(0, 1), (1, 2), (2, 3)}
    edges = adjacency(GraphConfig(kind="edges", edges=((1, 3), (3, 2))), 3)
    assert _edges(edges) == {(0, 2), (1, 2)}
    for adj in (complete, edges, adjacency(GraphConfig(kind="path"), 1)):
        assert adj.dtype == bool
        np.testing.assert_array_equal(adj, adj.T)
        assert not np.any(np.diag(adj))
    with pytest.raises(ScenarioError, match=r"graph\.edges"):
        GraphConfig(kind="edges")


def test_no_prior_fields_give_the_initialiser_and_placeholder_priors() -> None:
    given = scenario_from_mapping({"case": "spread"})
    assert given.filter.prior == "given" and initialiser_params(given) is None
    sc = scenario_from_mapping(
        {
            "case": "spread",
            "filter": {"prior": "none", "search_centre_ne_m": [50, -20], "search_radius_m": 250},
        }
    )
    init = initialiser_params(sc)
    assert init is not None
    assert init.search_centre_ne_m == (50.0, -20.0) and init.search_radius_m == 250.0
    assert init.window_epochs == round(sc.filter.init_window_s / sc.sensor.interval_s)
    assert search_radius_flown_m(sc) == 250.0 + sc.control.alpha_m
    mean, cov = target_priors(sc)
    np.testing.assert_array_equal(mean[:, :2], np.tile([50.0, -20.0], (3, 1)))
    assert np.all(np.sqrt(cov[:, 0, 0]) > sc.filter.search_radius_m)  # no information
