"""Records → RunData → metrics (gcs.records, gcs.report), replay (gcs.replay) and the tlog
writer (gcs.mavlink_client.TlogRecorder), on synthetic run folders whose metrics are checked by
hand."""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from estimator.core.dekf import metropolis_row
from estimator.core.rotation import euler_to_rotation
from estimator.core.scenario import (
    initial_tracker_states,
    paper_scenario,
    target_priors,
    tracker_params,
)
from estimator.core.tracker import (
    InformationMessage,
    correct,
    fuse_predict_control,
    initial_tracker_state,
)
from gcs.cli import main
from gcs.metrics import compute_run_metrics
from gcs.records import RecordError, load_run_records, read_jsonl, run_data_from_records
from gcs.replay import replay_run
from gcs.report import RunSettings, resolve_settings, write_report

DT = 0.1
STEPS = 601  # k = 0 … 600: t = 0 … 60 s, so the 50–200 s window has 101 samples
TARGET = [0.0, 0.0, 0.0]
U_MIN, U_MAX = (0.0, -1.0, -1.0, -1.0), (10.0, 1.0, 1.0, 1.0)


def _write_jsonl(path: Path, lines: list[dict[str, Any]], tail: str = "") -> None:
    path.write_text("".join(json.dumps(x) + "\n" for x in lines) + tail)


def _companion_line(k: int, sysid: int, north_m: float) -> dict[str, Any]:
    """Tracker at (north, 0, −20) with p_d 3 m below it; estimate (3, 4, 0) m off the target
    (error 5 m, horizontal 5 m); circle of radius 20 about the target; equal γ."""
    return {
        "t_s": k * DT,
        "k": k,
        "sysid": sysid,
        "position_ned_m": [north_m, 0.0, -20.0],
        "attitude_rad": [0.0, 0.0, 0.5],
        "gamma_rad": 0.01 * k,
        "slot_rad": 0.0 if sysid == 1 else -math.pi / 2,
        "radius_m": 20.0,
        "centre_ned_m": TARGET,
        "reference_point_ned_m": [north_m, 0.0, -17.0],
        "u": [7.0 if k == 100 else 5.0, 0.1, 0.0, -0.1],
        "estimates": [
            {
                "id": 1,
                "position_ned_m": [3.0, 4.0, 0.0],
                "velocity_ned_mps": [0.0, 0.0, 0.0],
                "sigma_position_m": 2.0,
            }
        ],
    }


def _truth_line(k: int) -> dict[str, Any]:
    return {
        "t_s": round(k * DT, 9),
        "k": k,
        "targets": [{"id": 1, "position_ned_m": TARGET, "velocity_ned_mps": [0.0, 0.0, 0.0]}],
        "vehicles": [],
    }


@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    _write_jsonl(tmp_path / "truth.jsonl", [_truth_line(k) for k in range(STEPS)])
    for sysid, north in ((1, 10.0), (2, -10.0)):
        _write_jsonl(
            tmp_path / f"companion-{sysid}.jsonl",
            [_companion_line(k, sysid, north) for k in range(STEPS)],
        )
    return tmp_path


def _run(directory: Path) -> Any:
    return run_data_from_records(
        load_run_records(directory), dt_s=DT, u_min=U_MIN, u_max=U_MAX, case="spread"
    )


def test_records_give_hand_checked_metrics(run_dir: Path) -> None:
    run = _run(run_dir)
    assert run.trackers == 2 and run.seeds == 1 and run.targets == 1
    np.testing.assert_allclose(run.t_s, np.arange(STEPS) * DT)
    m = compute_run_metrics(run)
    assert m["position_rmse_m"]["t0_200"] == pytest.approx(5.0)
    assert m["position_rmse_m"]["t50_200"] == pytest.approx(5.0)
    assert m["horizontal_rmse_m"]["t50_200"] == pytest.approx(5.0)
    assert m["final_position_rmse_m"] == pytest.approx(5.0)
    assert m["path_error_m"]["t50_200"] == pytest.approx(3.0)
    assert m["targets_inside_fraction"] == 1.0  # target at the centre, radius 20
    assert m["phase_error_deg"]["t50_200"] == pytest.approx(0.0, abs=1e-9)  # equal γ
    assert m["max_surge_mps"] == 7.0
    assert m["min_separation_m"] == pytest.approx(20.0)
    assert m["diverged_runs"] == 0


def test_alignment_keeps_only_steps_every_file_has(run_dir: Path) -> None:
    lines = read_jsonl(run_dir / "companion-2.jsonl")
    _write_jsonl(run_dir / "companion-2.jsonl", [x for x in lines if x["k"] != 7])
    truth = read_jsonl(run_dir / "truth.jsonl")
    _write_jsonl(run_dir / "truth.jsonl", [x for x in truth if x["k"] != 9])
    run = _run(run_dir)
    ks = np.rint(run.t_s / DT).astype(int)
    assert 7 not in ks and 9 not in ks
    assert len(ks) == STEPS - 2


def test_truncated_last_line_is_ignored(run_dir: Path) -> None:
    path = run_dir / "companion-1.jsonl"
    text = path.read_text()
    path.write_text(text + '{"t_s": 60.1, "k": 601, "sysid": 1, "posit')  # killed mid-write
    assert len(read_jsonl(path)) == STEPS
    assert _run(run_dir).t_s.shape == (STEPS,)


def test_corrupt_line_in_the_middle_is_named(run_dir: Path) -> None:
    path = run_dir / "truth.jsonl"
    lines = path.read_text().splitlines()
    lines[4] = "{not json"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(RecordError, match=r"truth\.jsonl:5: not JSON"):
        load_run_records(run_dir)


def test_missing_folder_and_files_are_one_line_errors(tmp_path: Path, run_dir: Path) -> None:
    with pytest.raises(RecordError, match="no such run folder"):
        load_run_records(tmp_path / "nope")
    (run_dir / "truth.jsonl").unlink()
    with pytest.raises(RecordError, match=r"truth\.jsonl: no such file"):
        load_run_records(run_dir)


def test_missing_field_is_named(run_dir: Path) -> None:
    path = run_dir / "companion-1.jsonl"
    lines = read_jsonl(path)
    del lines[3]["radius_m"]
    _write_jsonl(path, lines)
    with pytest.raises(RecordError, match=r"companion-1\.jsonl: step 3: missing field 'radius_m'"):
        _run(run_dir)


def test_report_writes_metrics_json_and_cli_exit_codes(
    run_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    settings = RunSettings(scenario=paper_scenario("spread", 2))
    document, written = write_report(run_dir, settings, make_figures=False)
    on_disk = json.loads((run_dir / "metrics.json").read_text())
    assert on_disk["runs"] == document["runs"]
    assert on_disk["runs"][0]["position_rmse_m"]["t50_200"] == pytest.approx(5.0)
    assert on_disk["runs"][0]["seeds"] == 1
    assert any(p.suffix == ".csv" for p in written)

    assert main(["report", str(run_dir), "--no-figures", "--trackers", "2"]) == 0
    capsys.readouterr()
    assert main(["report", str(run_dir / "missing"), "--no-figures"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such run folder" in err[0]


def test_settings_come_from_run_json(tmp_path: Path) -> None:
    (tmp_path / "run.json").write_text(
        json.dumps({"case": "sync", "trackers": 2, "profile": "velocity", "wall_s": 12.5})
    )
    s = resolve_settings(tmp_path)
    assert s.scenario.name == "sync" and s.scenario.trackers == 2
    assert s.profile == "velocity" and s.wall_s == 12.5
    assert resolve_settings(tmp_path, case="spread").scenario.name == "spread"


# ---------------------------------------------------------------------------------- replay


def _companion_records(tmp_path: Path, steps: int = 45) -> None:
    """A lone tracker's records written the way estimator.runtime writes them: the core run
    with ranges every 20 steps (the 2 s of the paper) from a fixed pose."""
    sc = paper_scenario("spread", 1)
    params = tracker_params(sc)
    mean, cov = target_priors(sc)
    gamma0 = initial_tracker_states(sc, "paper_safe")[2][0]
    state = initial_tracker_state(params, mean, cov, np.asarray(gamma0))
    ids = [v.id for v in sc.vessels]
    n = mean.shape[-1]
    rows, cols = np.triu_indices(n)
    rng = np.random.default_rng(1)
    position = np.array([55.0, -60.0, -25.0])
    attitude = np.array([0.0, 0.0, 0.3])
    lines = []
    for k in range(steps):
        ranges = np.full(len(ids), np.nan)
        used = []
        if k % 20 == 0:
            ranges = 80.0 + 10.0 * rng.standard_normal(len(ids))
            used = [
                {"id": i, "t_s": k * DT, "range_m": float(r)}
                for i, r in zip(ids, ranges, strict=True)
            ]
        state, own = correct(params, state, ranges, position)
        state_k = state
        state, u, _g, diag = fuse_predict_control(
            params, state, metropolis_row(0, np.zeros(0)),
            InformationMessage(information_vector=own.information_vector[None],
                               information_matrix=own.information_matrix[None]),
            np.zeros(0), np.zeros(0), np.zeros(0), np.asarray(0.0), position,
            euler_to_rotation(attitude), k * DT,
        )  # fmt: skip
        lines.append(
            {
                "t_s": k * DT, "k": k, "sysid": 1,
                "position_ned_m": position.tolist(), "attitude_rad": attitude.tolist(),
                "gamma_rad": float(state_k.gamma_rad), "slot_rad": 0.0,
                "radius_m": float(diag.radius_m), "centre_ned_m": diag.centre_ned_m.tolist(),
                "reference_point_ned_m": diag.reference_point_ned_m.tolist(),
                "u": u.tolist(), "setpoint": {},
                "estimates": [
                    {"id": i, "position_ned_m": diag.estimate_position_ned_m[j].tolist(),
                     "velocity_ned_mps": diag.estimate_velocity_ned_mps[j].tolist(),
                     "sigma_position_m": float(diag.sigma_position_m[j])}
                    for j, i in enumerate(ids)
                ],
                "ranges": used,
                "fused": [{"sysid": 1, "k": k, "degree": 0, "targets": [
                    {"id": i, "information_vector": own.information_vector[j].tolist(),
                     "information_matrix_upper": own.information_matrix[j][rows, cols].tolist()}
                    for j, i in enumerate(ids)]}],
                "peer_gamma": [], "rank": 0, "live": [1], "neighbours": [],
            }
        )  # fmt: skip
    _write_jsonl(tmp_path / "companion-1.jsonl", lines)
    _write_jsonl(tmp_path / "truth.jsonl", [_truth_line(k) for k in range(steps)])


def test_replay_reproduces_records_and_catches_a_perturbation(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _companion_records(tmp_path)
    settings = RunSettings(scenario=paper_scenario("spread", 1))
    (result,) = replay_run(tmp_path, settings)
    assert result.steps == 45
    assert result.max_estimate_deviation <= 1e-12
    assert result.max_gamma_deviation_rad is not None and result.max_gamma_deviation_rad <= 1e-12
    assert main(["replay", str(tmp_path), "--trackers", "1"]) == 0
    capsys.readouterr()
    (tmp_path / "truth.jsonl").unlink()  # a real flight has no truth: replay needs none
    assert replay_run(tmp_path, settings)[0].max_estimate_deviation <= 1e-12

    # A recorded estimate 1e-6 m off (an input the core did not produce) must be flagged.
    path = tmp_path / "companion-1.jsonl"
    lines = read_jsonl(path)
    lines[30]["estimates"][1]["position_ned_m"][0] += 1e-6
    _write_jsonl(path, lines)
    (result,) = replay_run(tmp_path, settings)
    assert result.worst_k == 30
    assert result.max_estimate_deviation == pytest.approx(1e-6, rel=1e-3)
    assert main(["replay", str(tmp_path), "--trackers", "1"]) == 1
    assert "ABOVE tolerance" in capsys.readouterr().out


def test_replay_detects_a_changed_range(tmp_path: Path) -> None:
    _companion_records(tmp_path)
    path = tmp_path / "companion-1.jsonl"
    lines = read_jsonl(path)
    lines[20]["ranges"][0]["range_m"] += 1.0  # the input changed, the outputs did not
    _write_jsonl(path, lines)
    (result,) = replay_run(tmp_path, RunSettings(scenario=paper_scenario("spread", 1)))
    assert result.max_estimate_deviation > 1e-6
    assert result.worst_k is not None and result.worst_k >= 20


# ------------------------------------------------------------------------------------ tlog


def test_tlog_recorder_writes_a_log_pymavlink_reads(tmp_path: Path) -> None:
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    from gcs.mavlink_client import TlogRecorder, read_tlog, tlog_heartbeats

    path = tmp_path / "mavlink.tlog"
    recorder = TlogRecorder("udpin:127.0.0.1:0", path, unix_clock=lambda: 1_700_000_000.25)
    try:
        port = recorder._client._conn.port.getsockname()[1]
        senders = [
            mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=s) for s in (1, 2)
        ]
        counts = {1: 3, 2: 2}
        for sender, s in zip(senders, (1, 2), strict=True):
            for _ in range(counts[s]):
                sender.mav.heartbeat_send(2, 3, 0, 4, 4)
            sender.mav.attitude_send(0, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)
        deadline = time.monotonic() + 5.0
        while recorder.packets < 7 and time.monotonic() < deadline:
            recorder.poll()
            recorder.wait_readable(0.05)
        for sender in senders:
            sender.close()
    finally:
        recorder.close()
    assert tlog_heartbeats(path) == counts
    packets = read_tlog(path)
    assert len(packets) == 7
    assert all(t == pytest.approx(1_700_000_000.25) for t, _s, _m in packets)
    assert sum(m == "ATTITUDE" for _t, _s, m in packets) == 2


def test_engagement_alignment_starts_when_every_companion_streams(run_dir: Path) -> None:
    # Companion 1 streams from k = 30, companion 2 from k = 45 (after takeoff, as on a real
    # autopilot); before that both were "engaging" and their estimates were 100 m off.
    for sysid, first in ((1, 30), (2, 45)):
        path = run_dir / f"companion-{sysid}.jsonl"
        lines = read_jsonl(path)
        for line in lines:
            streaming = line["k"] >= first
            line["engagement"] = "streaming" if streaming else "engaging"
            if not streaming:
                line["estimates"][0]["position_ned_m"] = [100.0, 0.0, 0.0]
        _write_jsonl(path, lines)
    records = load_run_records(run_dir)
    fleet = run_data_from_records(records, dt_s=DT, u_min=U_MIN, u_max=U_MAX, case="spread")
    engaged = run_data_from_records(
        records, dt_s=DT, u_min=U_MIN, u_max=U_MAX, case="spread", align="engagement"
    )
    np.testing.assert_allclose(engaged.t_s, np.arange(STEPS - 45) * DT)
    assert compute_run_metrics(engaged)["position_rmse_m"]["t0_200"] == pytest.approx(5.0)
    assert compute_run_metrics(fleet)["position_rmse_m"]["t0_200"] > 10.0  # control
    for line in (lines := read_jsonl(run_dir / "companion-2.jsonl")):
        line["engagement"] = "engaging"
    _write_jsonl(run_dir / "companion-2.jsonl", lines)
    with pytest.raises(RecordError, match="never all streaming"):
        run_data_from_records(
            load_run_records(run_dir), dt_s=DT, u_min=U_MIN, u_max=U_MAX, case="spread",
            align="engagement",
        )  # fmt: skip
