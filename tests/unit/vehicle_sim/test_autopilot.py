"""The pure autopilot: modes, arming rules, navigation commands, setpoints, failsafe, params."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from vehicle_sim.core import autopilot as ap

GROUND = np.zeros(3)
AIR = np.array([0.0, 0.0, -20.0])


def table(**overrides: float) -> ap.ParameterTable:
    t = ap.make_parameter_table(sysid=1)
    for name, value in overrides.items():
        t = t.with_value(name, value)
    return t


def armed_guided_flying() -> ap.AutopilotState:
    return ap.initial_state(airborne=True)


def test_initial_states() -> None:
    ground = ap.initial_state(airborne=False)
    assert (ground.mode, ground.armed, ground.landed) == (ap.Mode.STABILIZE, False, True)
    air = ap.initial_state(airborne=True)
    assert (air.mode, air.armed, air.landed) == (ap.Mode.GUIDED, True, False)


def test_mode_numbers_are_arducopter() -> None:
    assert [int(m) for m in ap.Mode] == [0, 4, 5, 6, 9]


def test_set_mode_known_and_unknown() -> None:
    s = ap.initial_state(airborne=False)
    out = ap.set_mode(s, 4, t_s=0.0)
    assert out.result is ap.Result.ACCEPTED and out.state.mode is ap.Mode.GUIDED
    assert any("GUIDED" in t.text for t in out.texts)
    bad = ap.set_mode(s, 3, t_s=0.0)  # AUTO: not simulated
    assert bad.result is ap.Result.UNSUPPORTED and bad.state == s


def test_arming_waits_for_readiness_delay() -> None:
    t = table(HW_READY_DELAY=40.0)
    s = ap.initial_state(airborne=False)
    early = ap.arm_disarm(s, t, arm=True, force=False, t_s=39.9)
    assert early.result is ap.Result.TEMPORARILY_REJECTED and not early.state.armed
    assert early.texts and early.texts[0].text.startswith("PreArm")
    late = ap.arm_disarm(s, t, arm=True, force=False, t_s=40.0)
    assert late.result is ap.Result.ACCEPTED and late.state.armed
    forced = ap.arm_disarm(s, t, arm=True, force=True, t_s=1.0)
    assert forced.state.armed
    unchecked = ap.arm_disarm(s, t.with_value("ARMING_CHECK", 0), arm=True, force=False, t_s=1.0)
    assert unchecked.state.armed


def test_arming_refused_in_rtl_and_land() -> None:
    for mode in (ap.Mode.RTL, ap.Mode.LAND):
        s = ap.set_mode(ap.initial_state(airborne=False), mode, t_s=0.0).state
        out = ap.arm_disarm(s, table(), arm=True, force=False, t_s=0.0)
        assert out.result is ap.Result.FAILED and not out.state.armed


def test_disarm_in_flight_needs_force() -> None:
    s = armed_guided_flying()
    out = ap.arm_disarm(s, table(), arm=False, force=False, t_s=5.0)
    assert out.result is ap.Result.FAILED and out.state.armed
    forced = ap.arm_disarm(s, table(), arm=False, force=True, t_s=5.0)
    assert forced.result is ap.Result.ACCEPTED and not forced.state.armed


def test_disarm_delay_on_the_ground() -> None:
    t = table(DISARM_DELAY=10)
    s = ap.arm_disarm(ap.initial_state(airborne=False), t, arm=True, force=False, t_s=2.0).state
    s9, texts9 = ap.update(s, t, t_s=11.9, position_local_ned_m=GROUND)
    assert s9.armed and texts9 == ()
    s10, texts10 = ap.update(s9, t, t_s=12.0, position_local_ned_m=GROUND)
    assert not s10.armed and "DISARM_DELAY" in texts10[0].text
    never = table(DISARM_DELAY=0)
    s_never = ap.arm_disarm(ap.initial_state(airborne=False), never, arm=True, force=False, t_s=0)
    assert ap.update(s_never.state, never, t_s=1e4, position_local_ned_m=GROUND)[0].armed


def test_takeoff_rules() -> None:
    t = table()
    ground = ap.initial_state(airborne=False)
    assert ap.takeoff(ground, t, height_m=10, t_s=0).result is ap.Result.FAILED  # STABILIZE
    guided = ap.set_mode(ground, ap.Mode.GUIDED, t_s=0).state
    assert ap.takeoff(guided, t, height_m=10, t_s=0).result is ap.Result.FAILED  # disarmed
    armed = ap.arm_disarm(guided, t, arm=True, force=False, t_s=0).state
    assert ap.takeoff(armed, t, height_m=math.nan, t_s=0).result is ap.Result.DENIED
    assert ap.takeoff(armed, t, height_m=-1, t_s=0).result is ap.Result.DENIED
    ok = ap.takeoff(armed, t, height_m=10, t_s=0)
    assert ok.result is ap.Result.ACCEPTED and ok.state.takeoff_down_m == -10.0
    assert not ok.state.landed
    again = ap.takeoff(armed_guided_flying(), t, height_m=10, t_s=0)
    assert again.result is ap.Result.FAILED  # already flying


def test_takeoff_climbs_at_wpnav_speed_up_and_completes() -> None:
    t = table(WPNAV_SPEED_UP=250.0)
    s = ap.set_mode(ap.initial_state(airborne=False), ap.Mode.GUIDED, t_s=0).state
    s = ap.arm_disarm(s, t, arm=True, force=False, t_s=0).state
    s = ap.takeoff(s, t, height_m=10, t_s=0).state
    d = ap.demand(s, t, position_local_ned_m=GROUND, yaw_rad=0.0)
    assert d.kind is ap.DemandKind.VELOCITY and d.velocity_ned_mps == (0.0, 0.0, -2.5)
    # Near the target the climb slows (proportional), never overshooting the command.
    d_near = ap.demand(s, t, position_local_ned_m=np.array([0, 0, -9.5]), yaw_rad=0.0)
    assert d_near.velocity_ned_mps[2] == pytest.approx(-0.5)
    done, texts = ap.update(s, t, t_s=5.0, position_local_ned_m=np.array([0, 0, -9.95]))
    assert done.takeoff_down_m is None and "Takeoff complete" in texts[0].text
    # The disarm delay does not apply in the air.
    assert ap.update(done, t, t_s=100.0, position_local_ned_m=np.array([0, 0, -10.0]))[0].armed


def test_land_descends_and_disarms_on_touchdown() -> None:
    t = table(LAND_SPEED=50)
    s = ap.land(armed_guided_flying(), t_s=0).state
    assert s.mode is ap.Mode.LAND
    d = ap.demand(s, t, position_local_ned_m=AIR, yaw_rad=0.0)
    assert d.velocity_ned_mps == (0.0, 0.0, 0.5)
    s_air, _ = ap.update(s, t, t_s=1.0, position_local_ned_m=AIR)
    assert s_air.armed
    s_down, texts = ap.update(s, t, t_s=40.0, position_local_ned_m=np.array([0, 0, -0.01]))
    assert not s_down.armed and s_down.landed
    assert next(x.text for x in texts) == "Land complete"


def test_rtl_phases_climb_return_land() -> None:
    t = table(RTL_ALT=1500, WPNAV_SPEED=500)
    s = ap.return_to_launch(armed_guided_flying(), t_s=0).state
    low = np.array([30.0, 40.0, -5.0])
    d = ap.demand(s, t, position_local_ned_m=low, yaw_rad=0.0)
    assert d.velocity_ned_mps[2] < 0  # climbs to RTL_ALT first
    s, _ = ap.update(s, t, t_s=1.0, position_local_ned_m=np.array([30.0, 40.0, -15.0]))
    assert s.rtl_phase == 1
    d = ap.demand(s, t, position_local_ned_m=np.array([30.0, 40.0, -15.0]), yaw_rad=0.0)
    # Toward home (−30, −40)/50 at WPNAV_SPEED 5 m/s.
    assert d.velocity_ned_mps == pytest.approx((-3.0, -4.0, 0.0))
    s, texts = ap.update(s, t, t_s=2.0, position_local_ned_m=np.array([0.1, 0.1, -15.0]))
    assert s.rtl_phase == 2 and texts
    s, texts = ap.update(s, t, t_s=50.0, position_local_ned_m=np.array([0.1, 0.1, 0.0]))
    assert not s.armed


def rates(s: ap.AutopilotState, t_s: float, **kw: object) -> ap.SetpointOutcome:
    args: dict[str, object] = {
        "vehicle_model": "unicycle",
        "type_mask": 128,
        "body_rates_rad_s": (0.1, 0.2, 0.3),
        "thrust": 0.5,
        "t_s": t_s,
    }
    args.update(kw)
    return ap.accept_attitude_target(s, table(), **args)  # type: ignore[arg-type]


def velocity(s: ap.AutopilotState, t_s: float, **kw: object) -> ap.SetpointOutcome:
    args: dict[str, object] = {
        "vehicle_model": "multirotor",
        "frame": 1,
        "type_mask": 1479,
        "velocity_mps": (1.0, 2.0, -0.5),
        "yaw_rad": 0.0,
        "yaw_rate_rad_s": 0.2,
        "current_yaw_rad": 0.0,
        "t_s": t_s,
    }
    args.update(kw)
    return ap.accept_position_target(s, **args)  # type: ignore[arg-type]


def test_attitude_target_thrust_is_surge_between_limits() -> None:
    out = rates(armed_guided_flying(), 1.0, thrust=0.25)
    assert out.accepted
    d = ap.demand(out.state, table(), position_local_ned_m=AIR, yaw_rad=0.0)
    # v = v_min + 0.25 (v_max − v_min) = 0 + 0.25·10.
    assert d.kind is ap.DemandKind.RATES and d.u == (2.5, 0.1, 0.2, 0.3)


def test_attitude_target_rejections_say_so_once() -> None:
    s = armed_guided_flying()
    bad = rates(s, 1.0, type_mask=0)
    assert not bad.accepted and len(bad.texts) == 1
    again = rates(bad.state, 1.1, type_mask=0)
    assert not again.accepted and again.texts == ()  # same reason: silent
    assert not rates(s, 1.0, thrust=1.5).accepted
    assert not rates(s, 1.0, thrust=math.nan).accepted
    assert not rates(s, 1.0, body_rates_rad_s=(math.inf, 0.0, 0.0)).accepted
    assert not rates(s, 1.0, vehicle_model="multirotor").accepted


def test_setpoints_outside_guided_are_ignored() -> None:
    loiter = ap.set_mode(armed_guided_flying(), ap.Mode.LOITER, t_s=0).state
    out = rates(loiter, 1.0)
    assert not out.accepted and "GUIDED" in out.texts[0].text
    assert ap.demand(out.state, table(), position_local_ned_m=AIR, yaw_rad=0).kind is (
        ap.DemandKind.VELOCITY
    )
    landed = ap.set_mode(ap.initial_state(airborne=False), ap.Mode.GUIDED, t_s=0).state
    assert not velocity(landed, 1.0).accepted  # disarmed


@pytest.mark.parametrize("mask", [3527, 1479, 2503])
def test_velocity_masks_accepted(mask: int) -> None:
    out = velocity(armed_guided_flying(), 1.0, type_mask=mask, yaw_rad=1.0)
    assert out.accepted
    d = ap.demand(out.state, table(), position_local_ned_m=AIR, yaw_rad=0.5)
    assert d.velocity_ned_mps == (1.0, 2.0, -0.5)
    expected_rate = {3527: 0.0, 1479: 0.2, 2503: 2.0 * 0.5}[mask]
    assert d.yaw_rate_rad_s == pytest.approx(expected_rate)


def test_velocity_rejections() -> None:
    s = armed_guided_flying()
    assert not velocity(s, 1.0, type_mask=3576).accepted  # position target
    assert not velocity(s, 1.0, frame=0).accepted  # MAV_FRAME_GLOBAL
    assert not velocity(s, 1.0, velocity_mps=(math.nan, 0.0, 0.0)).accepted
    assert not velocity(s, 1.0, vehicle_model="unicycle").accepted
    # NaN in an ignored field does not matter.
    assert velocity(s, 1.0, type_mask=3527, yaw_rad=math.nan, yaw_rate_rad_s=math.nan).accepted


def test_body_frame_velocity_is_rotated_by_yaw() -> None:
    out = velocity(
        armed_guided_flying(), 1.0, frame=8, type_mask=3527, velocity_mps=(1.0, 0.0, 0.0),
        current_yaw_rad=math.pi / 2,
    )  # fmt: skip
    d = ap.demand(out.state, table(), position_local_ned_m=AIR, yaw_rad=math.pi / 2)
    assert d.velocity_ned_mps == pytest.approx((0.0, 1.0, 0.0))


def test_guid_timeout_holds_and_resumes() -> None:
    t = table(GUID_TIMEOUT=3.0)
    s = rates(armed_guided_flying(), 10.0).state
    s, texts = ap.update(s, t, t_s=13.0, position_local_ned_m=AIR)
    assert not s.holding and texts == ()
    s, texts = ap.update(s, t, t_s=13.1, position_local_ned_m=AIR)
    assert s.holding and s.mode is ap.Mode.GUIDED and "holding" in texts[0].text
    d = ap.demand(s, t, position_local_ned_m=AIR, yaw_rad=0.0)
    assert d.kind is ap.DemandKind.VELOCITY and d.velocity_ned_mps == (0.0, 0.0, 0.0)
    resumed = rates(s, 14.0)
    assert resumed.accepted and not resumed.state.holding and resumed.texts
    # The hold is said once.
    assert ap.update(s, t, t_s=20.0, position_local_ned_m=AIR)[1] == ()


def test_param_encoding_is_c_cast() -> None:
    assert ap.encode_param_value(10, ap.ParamType.INT8) == 10.0
    assert ap.encode_param_value(0.1, ap.ParamType.REAL32) == pytest.approx(0.1, abs=1e-8)
    # float32 rounding, not float64.
    assert ap.encode_param_value(0.1, ap.ParamType.REAL32) != 0.1
    spec = ap.PARAMETER_SPECS[ap.ParameterTable.index("DISARM_DELAY")]
    assert ap.decode_param_value(5.0, spec) == 5.0
    assert ap.decode_param_value(4.9999997, spec) == 5.0  # float32 noise on an integer
    assert isinstance(ap.decode_param_value(200.0, spec), str)  # INT8 range
    assert isinstance(ap.decode_param_value(math.nan, spec), str)


def test_set_parameter_changes_table_or_refuses() -> None:
    t = table()
    t2, text = ap.set_parameter(t, "GUID_TIMEOUT", 5.0)
    assert text is None and t2["GUID_TIMEOUT"] == 5.0
    t3, text = ap.set_parameter(t, "GUID_TIMEOUT", 0.0)  # below 0.1
    assert text is not None and t3 is t
    t4, text = ap.set_parameter(t, "NO_SUCH_PARAM", 1.0)
    assert text is not None and t4 is t
    t5, text = ap.set_parameter(t, "HW_V_MIN", 20.0)  # above HW_V_MAX 10
    assert text is not None and t5 is t


def test_parameter_table_names_are_unique_and_short() -> None:
    names = [s.name for s in ap.PARAMETER_SPECS]
    assert len(names) == len(set(names))
    assert all(len(n) <= 16 for n in names)
    for required in ("MAV_SYSID", "GUID_TIMEOUT", "DISARM_DELAY", "HW_READY_DELAY"):
        assert required in names
    t = ap.make_parameter_table(sysid=7)
    assert t["MAV_SYSID"] == 7 and t["DISARM_DELAY"] == 10 and t["GUID_TIMEOUT"] == 3.0


def test_status_text_is_cut_to_50_chars() -> None:
    assert len(ap.StatusText(ap.Severity.INFO, "x" * 80).text) == 50


_floats = st.floats(allow_nan=True, allow_infinity=True, width=32)
_op = st.one_of(
    st.tuples(st.just("arm"), st.booleans(), st.booleans()),
    st.tuples(st.just("mode"), st.integers(-1, 12)),
    st.tuples(st.just("takeoff"), st.one_of(st.floats(0.5, 60.0), _floats)),
    st.tuples(st.just("land")),
    st.tuples(st.just("rtl")),
    # setpoints: well-formed ones (taken when flying in GUIDED), and anything at all
    st.tuples(
        st.just("rates"),
        st.just(ap.ATTITUDE_MASK_RATES_THRUST),
        st.floats(-2.0, 2.0),
        st.floats(0.0, 1.0),
    ),
    st.tuples(st.just("rates"), st.integers(0, 255), _floats, _floats),
    st.tuples(
        st.just("velocity"),
        st.sampled_from([1, 8]),
        st.sampled_from([3527, 1479, 2503]),
        st.floats(-20.0, 20.0),
    ),
    st.tuples(
        st.just("velocity"),
        st.sampled_from([1, 8, 0, 3]),
        st.sampled_from([3527, 1479, 2503, 0]),
        _floats,
    ),
    st.tuples(st.just("tick"), st.floats(0.0, 5.0), st.floats(-60.0, 0.0)),
)
# Every sequence is played from four starts: on the ground as booted ("ground"), or after a
# prefix that switches to GUIDED, arms and takes off to a drawn height ("taking_off"), climbs
# there ("flying"), then sends a well-formed setpoint ("setpoint"): three of four plays begin in
# the air, in every example.
STARTS = ("ground", "taking_off", "flying", "setpoint")


def _setpoint_for(model: str, level: float) -> tuple[Any, ...]:
    """A setpoint the vehicle takes in GUIDED flight; ``level`` ∈ [0, 1] sets thrust / speed."""
    if model == "unicycle":
        return ("rates", ap.ATTITUDE_MASK_RATES_THRUST, 0.1, level)
    return ("velocity", 1, ap.POSITION_MASK_VELOCITY, 20.0 * level - 10.0)


def _prefix(start: str, model: str, height: float, level: float) -> list[tuple[Any, ...]]:
    if start == "ground":
        return []
    ops: list[tuple[Any, ...]] = [("mode", int(ap.Mode.GUIDED)), ("arm", True, False),
                                  ("takeoff", height)]  # fmt: skip
    if start != "taking_off":
        ops.append(("tick", 1.0, -height))  # at the takeoff height: takeoff complete
    if start == "setpoint":
        ops.append(_setpoint_for(model, level))
    return ops


def _play(
    ops: list[tuple[Any, ...]], model: str, start: str, height: float = 20.0, level: float = 0.5
) -> set[str]:
    """Play ``ops`` on a vehicle booted on the ground, after the prefix of ``start`` (one of
    :data:`STARTS`), checking the state after every message; returns the in-flight situations
    met ("airborne", "rates", "velocity", "holding")."""
    t = table(DISARM_DELAY=3, GUID_TIMEOUT=1.0)
    v_min, v_max = t["HW_V_MIN"], t["HW_V_MAX"]
    s = ap.initial_state(airborne=False)
    now = 0.0
    position = GROUND.copy()
    met: set[str] = set()
    prefix = _prefix(start, model, height, level)
    for n, op in enumerate([*prefix, *ops]):
        if prefix and n == len(prefix):  # the random part starts in the air
            assert s.mode is ap.Mode.GUIDED and s.armed and not s.landed
            assert s.takeoff_down_m == (-height if start == "taking_off" else None)
            assert (s.setpoint is not None) == (start == "setpoint")
        kind = op[0]
        taken: ap.Demand | None = None  # what a setpoint taken now must make the vehicle do
        if kind == "arm":
            s = ap.arm_disarm(s, t, arm=op[1], force=op[2], t_s=now).state
        elif kind == "mode":
            s = ap.set_mode(s, op[1], t_s=now).state
        elif kind == "takeoff":
            s = ap.takeoff(s, t, height_m=op[1], t_s=now).state
        elif kind == "land":
            s = ap.land(s, t_s=now).state
        elif kind == "rtl":
            s = ap.return_to_launch(s, t_s=now).state
        elif kind == "rates":
            out = ap.accept_attitude_target(
                s, t, vehicle_model=model, type_mask=op[1],  # type: ignore[arg-type]
                body_rates_rad_s=(op[2], 0.0, op[3]), thrust=op[3], t_s=now,
            )  # fmt: skip
            s = out.state
            if out.accepted:
                surge = v_min + op[3] * (v_max - v_min)
                taken = ap.Demand(ap.DemandKind.RATES, u=(surge, op[2], 0.0, op[3]))
        elif kind == "velocity":
            out = ap.accept_position_target(
                s, vehicle_model=model, frame=op[1], type_mask=op[2],  # type: ignore[arg-type]
                velocity_mps=(op[3], 0.0, 0.0), yaw_rad=op[3], yaw_rate_rad_s=op[3],
                current_yaw_rad=0.0, t_s=now,
            )  # fmt: skip
            s = out.state
            if out.accepted and op[2] != ap.POSITION_MASK_VELOCITY_YAW:  # (yaw: a P loop)
                yaw_rate = op[3] if op[2] == ap.POSITION_MASK_VELOCITY_YAW_RATE else 0.0
                taken = ap.Demand(
                    ap.DemandKind.VELOCITY, velocity_ned_mps=(op[3], 0.0, 0.0),
                    yaw_rate_rad_s=yaw_rate,
                )  # fmt: skip
        else:
            now += op[1]
            position = np.array([0.0, 0.0, op[2] if not s.landed else 0.0])
            s, _ = ap.update(s, t, t_s=now, position_local_ned_m=position)
        d = ap.demand(s, t, position_local_ned_m=position, yaw_rad=0.0)
        assert all(math.isfinite(x) for x in (*d.u, *d.velocity_ned_mps, d.yaw_rate_rad_s))
        assert s.mode in ap.Mode
        # On the ground (or disarmed) the demand is GROUND; in the air it never is.
        assert (d.kind is ap.DemandKind.GROUND) == (not s.armed or s.landed)
        if not s.armed:
            assert s.landed and d.kind is ap.DemandKind.GROUND and s.setpoint is None
        if s.setpoint is not None:  # only taken, and kept, flying in GUIDED after the takeoff
            assert s.mode is ap.Mode.GUIDED and s.armed and not s.landed
            assert s.takeoff_down_m is None
            # GUID_TIMEOUT: holding exactly when the last setpoint is older than the timeout
            assert s.holding == (now - s.setpoint.t_s > t["GUID_TIMEOUT"])
        if taken is not None:  # a setpoint just taken ends any hold and is flown at once
            assert not s.holding and d == taken, (d, taken)
        if s.takeoff_down_m is not None:  # to the takeoff height, climbing at most WPNAV_SPEED_UP
            assert d.kind is ap.DemandKind.VELOCITY and d.velocity_ned_mps[:2] == (0.0, 0.0)
            climb = max(-t["WPNAV_SPEED_UP"] / 100.0, s.takeoff_down_m - float(position[2]))
            assert d.velocity_ned_mps[2] == climb
        if s.holding:
            assert s.mode is ap.Mode.GUIDED
            assert d == ap.Demand(ap.DemandKind.VELOCITY)  # stopped: zero velocity and yaw rate
            met.add("holding")
        if d.kind is ap.DemandKind.RATES:
            assert model == "unicycle" and s.mode is ap.Mode.GUIDED and 0.0 <= d.u[0] <= 10.0
            met.add("rates")
        if isinstance(s.setpoint, ap.VelocitySetpoint):
            assert model == "multirotor"
            if not s.holding:
                assert d.velocity_ned_mps == s.setpoint.velocity_ned_mps
                met.add("velocity")
        if s.armed and not s.landed:
            met.add("airborne")
    return met


@settings(deadline=None)
@given(
    st.lists(_op, max_size=40),
    st.sampled_from(["unicycle", "multirotor"]),
    st.floats(1.0, 60.0),
    st.floats(0.0, 1.0),
)
def test_any_message_sequence_keeps_the_state_consistent(
    ops: list[tuple[Any, ...]], model: str, height: float, level: float
) -> None:
    met = {start: _play(ops, model, start, height, level) for start in STARTS}
    # In every example three plays begin in the air, one with a setpoint taken (and checked).
    assert all("airborne" in met[start] for start in STARTS[1:])
    assert ("rates" if model == "unicycle" else "velocity") in met["setpoint"]
    for situation in ("airborne", "rates", "velocity", "holding"):  # --hypothesis-show-statistics
        event(f"{situation}: {[s for s in STARTS if situation in met[s]]}")


@pytest.mark.parametrize("model", ["unicycle", "multirotor"])
def test_the_property_reaches_the_in_flight_checks(model: str) -> None:
    """The checks of :func:`_play` in flight run: a setpoint taken after the takeoff prefix,
    the GUID_TIMEOUT hold, a resumed setpoint; none taken while taking off or on the ground."""
    setpoint = _setpoint_for(model, 0.8)
    ops = [("tick", 0.5, -20.0), ("tick", 1.0, -20.0), setpoint]
    flown = "rates" if model == "unicycle" else "velocity"
    assert _play(ops, model, "setpoint") == {"airborne", "holding", flown}
    assert _play(ops, model, "flying") == {"airborne", flown}  # no setpoint before the ticks
    assert _play([setpoint], model, "taking_off") == {"airborne"}  # refused while taking off
    assert _play([setpoint, *ops], model, "ground") == set()  # nothing is taken on the ground
