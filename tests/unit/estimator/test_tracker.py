"""Unit and closed-loop tests of one tracker step (estimator.core.tracker)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from estimator.core import dekf
from estimator.core.models import PAPER_MODEL, SURFACE_MODEL, TargetModel
from estimator.core.reference_path import phase_slots
from estimator.core.rotation import euler_to_rotation
from estimator.core.tracker import (
    InformationMessage,
    StepDiagnostics,
    TrackerParams,
    TrackerState,
    correct,
    fuse_predict_control,
    initial_tracker_state,
    make_tracker_params,
    predict_only,
)
from estimator.core.types import FloatArray, NonFiniteInputError
from vehicle_sim.core.kinematics import UnicycleLimits, unicycle_step
from vehicle_sim.core.range_sensor import (
    RangeSensorParams,
    draw_sensor_epochs,
    measure_ranges,
    sensor_rngs,
)
from vehicle_sim.core.vessel import paper_case_vessels, vessel_states

# The paper's priors in NED (v_down = +0.1) and P₀, and its trackers (paper_safe: h ≥ 10, level).
PRIOR_MEAN_NED = np.array(
    [
        [5.0, 0.0, 0.0, 0.2, 0.2, 0.1],
        [15.0, 10.0, 0.0, 0.2, 0.2, 0.1],
        [-10.0, 15.0, 0.0, 0.2, 0.2, 0.1],
    ]
)
PRIOR_VAR_NED = np.array([100.0, 100.0, 100.0, 1.0, 1.0, 0.1])
TRACKER_POS0 = np.array([[55.0, -60.0, -25.0], [80.0, 35.0, -10.0], [-70.0, 75.0, -10.0]])
TRACKER_ATT0 = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, math.pi / 2], [0.0, 0.0, 0.0]])
GAMMA0 = np.array([5.49, 4.71, 4.0])
U_MIN = np.array([0.0, -1.0, -1.0, -1.0])
U_MAX = np.array([10.0, 1.0, 1.0, 1.0])


def priors(model: TargetModel) -> tuple[FloatArray, FloatArray]:
    return model.from_paper_prior(PRIOR_MEAN_NED, PRIOR_VAR_NED)


@dataclass
class Run:
    t_s: FloatArray  # (T,)
    truth: FloatArray  # (T, M, 3)
    position: FloatArray  # (T, S, N, 3)
    estimate: FloatArray  # (T, S, N, M, 3)
    sigma: FloatArray  # (T, S, N, M)
    reference: FloatArray  # (T, S, N, 3)
    u: FloatArray  # (T, S, N, 4)
    gamma: FloatArray  # (T, S, N)
    states: list[TrackerState]


def closed_loop(
    params: TrackerParams, n: int, seeds: list[int], duration_s: float, keep_states: bool = False
) -> Run:
    """The paper's spreading case flown by n trackers (complete graph), seeds stacked."""
    dt = params.dt_s
    steps = round(duration_s / dt)
    t = np.arange(steps + 1) * dt
    vessels = paper_case_vessels("spread")
    truth, _ = vessel_states(vessels, t, None)
    m = len(vessels)
    sensor = RangeSensorParams(sigma_m=params.range_sigma_m, interval_s=2.0)
    every = round(2.0 / dt)
    draws = [draw_sensor_epochs(sensor_rngs(s), steps // every + 1, n, m) for s in seeds]
    noise = np.stack([d[0] for d in draws])  # (S, E, N, M)
    uniform = np.stack([d[1] for d in draws])
    S = len(seeds)
    pm, pc = priors(params.model)
    state = initial_tracker_state(params, pm, pc, np.broadcast_to(GAMMA0[:n], (S, n)))
    position = np.broadcast_to(TRACKER_POS0[:n], (S, n, 3)).copy()
    rotation = np.broadcast_to(euler_to_rotation(TRACKER_ATT0[:n]), (S, n, 3, 3)).copy()
    adj = ~np.eye(n, dtype=bool)
    weights = dekf.metropolis_weights(adj)
    mask = adj.astype(np.float64)
    slot = np.broadcast_to(phase_slots(np.arange(n), n), (S, n))
    limits = UnicycleLimits(u_min=(0.0, -1.0, -1.0, -1.0), u_max=(10.0, 1.0, 1.0, 1.0))
    T = steps + 1
    out = Run(
        t_s=np.asarray(t, dtype=np.float64),
        truth=truth,
        position=np.empty((T, S, n, 3)),
        estimate=np.empty((T, S, n, m, 3)),
        sigma=np.empty((T, S, n, m)),
        reference=np.empty((T, S, n, 3)),
        u=np.empty((T, S, n, 4)),
        gamma=np.empty((T, S, n)),
        states=[],
    )
    for k in range(T):
        if k % every == 0:
            e = k // every
            ranges = measure_ranges(position, truth[k], noise[:, e], uniform[:, e], sensor)
        else:
            ranges = np.full((S, n, m), np.nan)
        state, msg = correct(params, state, ranges, position)
        stacked = InformationMessage(
            information_vector=msg.information_vector[:, None],
            information_matrix=msg.information_matrix[:, None],
        )
        if keep_states:
            out.states.append(state)
        state, u, _, diag = fuse_predict_control(
            params, state, weights, stacked, state.gamma_rad[:, None, :],
            state.gamma_rate_rad_s[:, None, :], mask, slot, position, rotation, float(t[k]),
        )  # fmt: skip
        out.position[k] = position
        out.estimate[k] = diag.estimate_position_ned_m
        out.sigma[k] = diag.sigma_position_m
        out.reference[k] = diag.reference_point_ned_m
        out.u[k] = u
        out.gamma[k] = state.gamma_rad
        position, rotation = unicycle_step(position, rotation, u, dt, limits)
    return out


# --- initial state -----------------------------------------------------------------------


def test_initial_tracker_state_shapes_and_gamma_rate() -> None:
    params = make_tracker_params(model=PAPER_MODEL)
    pm, pc = priors(PAPER_MODEL)
    state = initial_tracker_state(params, pm, pc, np.zeros((4, 3)) + GAMMA0)  # (S=4, N=3)
    assert state.mean.shape == (4, 3, 3, 6)
    assert state.covariance.shape == (4, 3, 3, 6, 6)
    assert state.gamma_rad.shape == (4, 3)
    np.testing.assert_array_equal(state.gamma_rad[2], GAMMA0)
    np.testing.assert_array_equal(state.gamma_rate_rad_s, 0.1)  # γ̇(0) = ω̄
    # the first held circle is around the prior means: centre (10/3, 25/3, 0), r = max + α
    centre = np.array([10.0 / 3.0, 25.0 / 3.0, 0.0])
    np.testing.assert_allclose(state.held_centre_ned_m[1, 2], centre)
    far = max(math.hypot(x - centre[0], y - centre[1]) for x, y in PRIOR_MEAN_NED[:, :2])
    np.testing.assert_allclose(state.held_radius_m, far + 10.0)
    # a companion: no leading axes
    one = initial_tracker_state(params, pm, pc, np.asarray(4.0))
    assert one.mean.shape == (3, 6) and one.gamma_rad.shape == ()
    surface = make_tracker_params(model=SURFACE_MODEL, omega_bar_rad_s=0.2)
    pm4, pc4 = priors(SURFACE_MODEL)
    s4 = initial_tracker_state(surface, pm4, pc4, GAMMA0)
    assert s4.mean.shape == (3, 3, 4) and s4.covariance.shape == (3, 3, 4, 4)
    np.testing.assert_array_equal(s4.gamma_rate_rad_s, [0.2, 0.2, 0.2])
    with pytest.raises(NonFiniteInputError):
        initial_tracker_state(params, pm, pc, np.array([np.nan]))


def test_make_tracker_params_validates() -> None:
    p = make_tracker_params(model=PAPER_MODEL)
    np.testing.assert_array_equal(p.transition, PAPER_MODEL.transition_matrix(0.1))
    np.testing.assert_array_equal(p.process_noise, PAPER_MODEL.process_noise(0.1, 0.05**2))
    for kwargs in ({"dt_s": 0.0}, {"range_sigma_m": -1.0}, {"k_c": 0.0}, {"alpha_m": -1.0},
                   {"k_p": (0.5, 0.0, 0.5)}, {"u_min": (11.0, -1.0, -1.0, -1.0)},
                   {"gamma_dynamics": "fast"}, {"centre_method": "median"}):  # fmt: skip
        with pytest.raises(ValueError):
            make_tracker_params(model=PAPER_MODEL, **kwargs)


# --- closed loop ---------------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 3])
def test_closed_loop_smoke_spreading_case(n: int) -> None:
    params = make_tracker_params(model=PAPER_MODEL)
    run = closed_loop(params, n, seeds=[0, 1], duration_s=60.0)
    t = run.t_s
    late = t >= 40.0
    err = np.linalg.norm(run.estimate - run.truth[:, None, None], axis=-1)  # (T, S, N, M)
    # the prior propagated without ranges, for comparison
    pm, _ = priors(PAPER_MODEL)
    open_loop = pm[None, :, :3] + t[:, None, None] * pm[None, :, 3:]
    err_prior = np.linalg.norm(open_loop - run.truth, axis=-1)  # (T, M)
    # one tracker with the 6-state model sees the targets poorly; more trackers fuse better
    assert err[late].mean() < (0.8 if n == 1 else 0.5) * err_prior[late].mean()
    open_state = predict_only(
        params, initial_tracker_state(params, *priors(PAPER_MODEL), np.asarray(0.0)), 600
    )
    sigma_open = PAPER_MODEL.position_sigma(open_state.covariance)  # ≈ 108 m after 60 s
    assert np.all(run.sigma[-1] < 0.3 * sigma_open)
    # trackers reach their reference point: path error near |ε| ≈ 1.4 m
    path_err = np.linalg.norm(run.position - run.reference, axis=-1)
    assert np.all(path_err[late] < 12.0), float(path_err[late].max())
    assert float(np.median(path_err[late])) < 3.0
    # u within the limits, and finite
    assert np.all(run.u >= U_MIN) and np.all(run.u <= U_MAX)
    assert np.all(np.isfinite(run.position))
    # γ advances at about ω̄ = 0.1 rad/s
    rate = (run.gamma[-1] - run.gamma[round(40.0 / params.dt_s)]) / (t[-1] - 40.0)
    np.testing.assert_allclose(rate, 0.1, atol=0.02)
    if n == 3:  # consensus: the trackers keep their slots (phase differences stay constant)
        spread = run.gamma[late].max(axis=-1) - run.gamma[late].min(axis=-1)
        assert float(spread.max()) < 0.05


@pytest.mark.parametrize("model", [PAPER_MODEL, SURFACE_MODEL], ids=lambda m: m.name)
def test_batch_of_one_equals_row_of_batch_of_many(model: TargetModel) -> None:
    params = make_tracker_params(model=model)
    many = closed_loop(params, 3, seeds=[0, 1, 2], duration_s=12.0)
    one = closed_loop(params, 3, seeds=[1], duration_s=12.0)
    for name in ("position", "estimate", "sigma", "u", "gamma"):
        a, b = getattr(many, name)[:, 1], getattr(one, name)[:, 0]
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-12, err_msg=name)


def test_companion_call_without_leading_axes_equals_batch_row() -> None:
    """Tracker i called alone (weights (K,), messages (K, M, n)) reproduces its batch row."""
    params = make_tracker_params(model=PAPER_MODEL)
    run = closed_loop(params, 3, seeds=[0], duration_s=4.1, keep_states=True)
    adj = ~np.eye(3, dtype=bool)
    W = dekf.metropolis_weights(adj)
    i = 1
    for k in (0, 1, 20, 40):
        batch_state = run.states[k]  # after correct at step k: (S=1, N=3, …)
        position = run.position[k, 0]
        # rebuild the messages of step k from the batch's own correction
        ranges = np.full((3, 3), np.nan)
        if k % 20 == 0:
            noise, uniform = draw_sensor_epochs(sensor_rngs(0), k // 20 + 1, 3, 3)
            ranges = measure_ranges(
                position, run.truth[k], noise[-1], uniform[-1], RangeSensorParams()
            )
        z, omega = dekf.correct(
            params.model, batch_state.mean[0], batch_state.covariance[0], ranges, position, 10.0
        )
        own = TrackerState(
            mean=batch_state.mean[0, i],
            covariance=batch_state.covariance[0, i],
            gamma_rad=batch_state.gamma_rad[0, i],
            gamma_rate_rad_s=batch_state.gamma_rate_rad_s[0, i],
            held_centre_ned_m=batch_state.held_centre_ned_m[0, i],
            held_radius_m=batch_state.held_radius_m[0, i],
        )
        R = euler_to_rotation(TRACKER_ATT0)  # only used identically on both sides below
        new, u, _, diag = fuse_predict_control(
            params, own, W[i], InformationMessage(information_vector=z, information_matrix=omega),
            batch_state.gamma_rad[0], batch_state.gamma_rate_rad_s[0], adj[i].astype(float),
            phase_slots(np.array(i), 3), position[i], R[i], k * 0.1,
        )  # fmt: skip
        new_b, u_b, _, diag_b = fuse_predict_control(
            params, batch_state, W,
            InformationMessage(
                information_vector=z[None, None], information_matrix=omega[None, None]
            ),
            batch_state.gamma_rad[:, None, :], batch_state.gamma_rate_rad_s[:, None, :],
            adj.astype(float), phase_slots(np.arange(3), 3)[None], position[None], R[None], k * 0.1,
        )  # fmt: skip
        np.testing.assert_allclose(u, u_b[0, i], rtol=0, atol=1e-12)
        np.testing.assert_allclose(new.mean, new_b.mean[0, i], rtol=0, atol=1e-12)
        np.testing.assert_allclose(new.covariance, new_b.covariance[0, i], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(new.gamma_rad, new_b.gamma_rad[0, i], rtol=0, atol=1e-12)
        np.testing.assert_allclose(diag.centre_ned_m, diag_b.centre_ned_m[0, i], atol=1e-12)


def _literal_step_rows(params: TrackerParams) -> tuple[FloatArray, FloatArray]:
    """One fuse_predict_control step for two trackers with very different circles, batched and
    one by one; returns (γ batched, γ one by one)."""
    pm, pc = priors(PAPER_MODEL)
    small = pm.copy()
    small[:, :2] *= 0.1  # targets close together: small circle
    big = pm.copy()
    big[:, :2] *= 10.0  # spread out: big circle
    means = np.stack([small, big])
    covs = np.broadcast_to(pc * 0.01, (2, *pc.shape))  # σ small: converged, circle follows
    state = initial_tracker_state(params, means, covs, np.array([1.0, 2.0]))
    position = np.array([[30.0, 0.0, -20.0], [300.0, 0.0, -20.0]])
    R = np.broadcast_to(np.eye(3), (2, 3, 3))
    z, omega = dekf.information_form(state.mean, state.covariance)
    msgs = InformationMessage(information_vector=z[:, None], information_matrix=omega[:, None])
    args = (np.ones((2, 1)), msgs, np.zeros((2, 0)), np.zeros((2, 0)), np.zeros((2, 0)))
    _, _, g_batch, _ = fuse_predict_control(params, state, *args, np.zeros(2), position, R, 0.0)
    singles = []
    for b in range(2):
        sb = TrackerState(*(np.asarray(getattr(state, f)[b]) for f in (
            "mean", "covariance", "gamma_rad", "gamma_rate_rad_s", "held_centre_ned_m",
            "held_radius_m")))  # fmt: skip
        mb = InformationMessage(information_vector=z[b, None], information_matrix=omega[b, None])
        _, _, g, _ = fuse_predict_control(
            params, sb, np.ones(1), mb, np.zeros(0), np.zeros(0), np.zeros(0), np.asarray(0.0),
            position[b], R[b], 0.0,
        )  # fmt: skip
        singles.append(g)
    return g_batch, np.array(singles)


def test_batch_independence_normalised_gamma_dynamics() -> None:
    g_batch, g_single = _literal_step_rows(make_tracker_params(model=PAPER_MODEL))
    np.testing.assert_allclose(g_batch, g_single, rtol=0, atol=1e-12)


def test_batch_independence_literal_gamma_dynamics() -> None:
    g_batch, g_single = _literal_step_rows(
        make_tracker_params(model=PAPER_MODEL, gamma_dynamics="literal")
    )
    np.testing.assert_allclose(g_batch, g_single, rtol=0, atol=1e-12)


# --- the convergence hold --------------------------------------------------------------------


def _one_step(
    params: TrackerParams, cov_scale: float
) -> tuple[TrackerState, TrackerState, StepDiagnostics]:
    pm, pc = priors(PAPER_MODEL)
    state = initial_tracker_state(params, pm, pc, np.asarray(1.0))
    held = np.array([100.0, -50.0, 0.0])
    moved = pm.copy()
    moved[:, :3] += np.array([20.0, 30.0, 0.0])  # estimates now elsewhere
    state = TrackerState(
        mean=moved,
        covariance=pc * cov_scale,
        gamma_rad=state.gamma_rad,
        gamma_rate_rad_s=state.gamma_rate_rad_s,
        held_centre_ned_m=held,
        held_radius_m=np.asarray(33.0),
    )
    z, omega = dekf.information_form(state.mean, state.covariance)
    msgs = InformationMessage(information_vector=z[None], information_matrix=omega[None])
    new, _, _, diag = fuse_predict_control(
        params, state, np.ones(1), msgs, np.zeros(0), np.zeros(0), np.zeros(0), np.asarray(0.0),
        np.array([0.0, 0.0, -20.0]), np.eye(3), 0.0,
    )  # fmt: skip
    return state, new, diag


def test_convergence_hold_keeps_the_held_circle_while_sigma_is_large() -> None:
    params = make_tracker_params(model=PAPER_MODEL, convergence_sigma_m=30.0)
    # σ = √(3·100·4) ≈ 34.6 m > 30 m: hold
    state, new, diag = _one_step(params, 4.0)
    assert not bool(diag.converged)
    np.testing.assert_array_equal(diag.centre_ned_m, [100.0, -50.0, 0.0])
    assert float(diag.radius_m) == 33.0
    np.testing.assert_array_equal(diag.centre_velocity_ned_mps, 0.0)
    np.testing.assert_array_equal(new.held_centre_ned_m, [100.0, -50.0, 0.0])
    # σ = √300 ≈ 17.3 m < 30 m: the circle follows the estimates (mean centre, eq. 7)
    state, new, diag = _one_step(params, 1.0)
    assert bool(diag.converged)
    centre = state.mean[:, :3].mean(axis=0)
    np.testing.assert_allclose(diag.centre_ned_m, centre, atol=1e-9)
    np.testing.assert_allclose(new.held_centre_ned_m, centre, atol=1e-9)
    np.testing.assert_allclose(diag.centre_velocity_ned_mps, [0.2, 0.2, 0.1], atol=1e-9)


# Three targets, each with its own velocity: the mean (0.5, 0.533, −0.2) is none of the first's,
# the last's, the per-axis median, max or min, nor the sum.
MIXED_POSITION = np.array([[5.0, 0.0, 0.0], [40.0, 10.0, 0.0], [-10.0, 35.0, 0.0]])
MIXED_VELOCITY = np.array([[1.0, -0.5, 0.0], [-0.2, 2.0, 0.3], [0.7, 0.1, -0.9]])
HELD_CENTRE = np.array([100.0, -50.0, 0.0])


def _mixed_step(
    params: TrackerParams, sigma_m: FloatArray, velocity: FloatArray = MIXED_VELOCITY
) -> tuple[TrackerState, StepDiagnostics]:
    """One step of S rows (own message only) with the targets at MIXED_POSITION moving at
    ``velocity`` (M, 3) and position σ ``sigma_m`` (S, M), the held circle at HELD_CENTRE."""
    sig = np.atleast_2d(np.asarray(sigma_m, dtype=np.float64))
    S, M = sig.shape
    mean = np.broadcast_to(np.concatenate([MIXED_POSITION, velocity], axis=-1), (S, M, 6)).copy()
    variance = np.concatenate([np.repeat(sig[..., None] ** 2 / 3.0, 3, -1), np.ones((S, M, 3))], -1)
    cov = variance[..., None] * np.eye(6)
    state = TrackerState(
        mean=mean,
        covariance=cov,
        gamma_rad=np.ones(S),
        gamma_rate_rad_s=np.full(S, 0.1),
        held_centre_ned_m=np.broadcast_to(HELD_CENTRE, (S, 3)).copy(),
        held_radius_m=np.full(S, 33.0),
    )
    z, omega = dekf.information_form(mean, cov)
    msgs = InformationMessage(information_vector=z[:, None], information_matrix=omega[:, None])
    none = np.zeros((S, 0))
    position = np.broadcast_to(np.array([30.0, -40.0, -20.0]), (S, 3))
    R = np.broadcast_to(euler_to_rotation(np.array([0.0, 0.0, 0.7])), (S, 3, 3))
    new, _, _, diag = fuse_predict_control(
        params, state, np.ones((S, 1)), msgs, none, none, none, np.zeros(S), position, R, 0.0
    )
    return new, diag


def test_centre_velocity_is_the_mean_of_the_target_velocities() -> None:
    """Eq. (16)'s q̄̂₂ is the mean of the estimated target velocities (all targets converged)."""
    params = make_tracker_params(model=PAPER_MODEL, convergence_sigma_m=30.0)
    small = np.array([5.0, 8.0, 12.0])  # σ (m): all converged
    _, diag = _mixed_step(params, small)
    assert bool(diag.converged[0])
    mean_velocity = MIXED_VELOCITY.mean(axis=0)
    np.testing.assert_allclose(diag.estimate_velocity_ned_mps[0], MIXED_VELOCITY, atol=1e-9)
    np.testing.assert_allclose(diag.centre_velocity_ned_mps[0], mean_velocity, atol=1e-9)
    for wrong in (MIXED_VELOCITY[0], MIXED_VELOCITY[-1], np.median(MIXED_VELOCITY, axis=0),
                  MIXED_VELOCITY.max(axis=0), MIXED_VELOCITY.min(axis=0)):  # fmt: skip
        assert np.abs(wrong - mean_velocity).max() > 0.1  # the data tell them apart
    # The law sees only the mean: the same u with every target moving at the mean velocity …
    _, diag_mean = _mixed_step(params, small, np.broadcast_to(mean_velocity, (3, 3)))
    np.testing.assert_allclose(diag_mean.u_unsaturated, diag.u_unsaturated, rtol=0, atol=1e-9)
    # … and one target 0.9 m/s faster north moves q̄̂₂ by 0.3 m/s, whichever target it is.
    for j in range(3):
        faster = MIXED_VELOCITY.copy()
        faster[j, 0] += 0.9
        _, diag_j = _mixed_step(params, small, faster)
        np.testing.assert_allclose(
            diag_j.centre_velocity_ned_mps[0], mean_velocity + np.array([0.3, 0.0, 0.0]), atol=1e-9
        )
        assert np.abs(diag_j.u_unsaturated - diag.u_unsaturated).max() > 0.05


def test_convergence_needs_every_targets_sigma_below_the_threshold() -> None:
    """The hold is released only when all targets' σ ≤ threshold (not any, first, last or mean);
    each row of a batch decides for itself."""
    params = make_tracker_params(model=PAPER_MODEL, convergence_sigma_m=30.0)
    sigmas = np.array(
        [
            [10.0, 20.0, 28.0],  # all below: converged
            [10.0, 34.0, 20.0],  # the middle one above (first, last, min, mean 21 below)
            [34.0, 10.0, 20.0],  # the first above
            [10.0, 20.0, 34.0],  # the last above
            [31.0, 32.0, 33.0],  # all above
        ]
    )
    new, diag = _mixed_step(params, sigmas)
    np.testing.assert_allclose(diag.sigma_position_m, sigmas, rtol=1e-9)
    np.testing.assert_array_equal(diag.converged, [True, False, False, False, False])
    centre_now = MIXED_POSITION.mean(axis=0)
    np.testing.assert_allclose(diag.centre_ned_m[0], centre_now, atol=1e-9)
    np.testing.assert_allclose(new.held_centre_ned_m[0], centre_now, atol=1e-9)
    np.testing.assert_allclose(diag.centre_velocity_ned_mps[0], MIXED_VELOCITY.mean(axis=0))
    far = np.linalg.norm(MIXED_POSITION[:, :2] - centre_now[:2], axis=-1).max()
    np.testing.assert_allclose(diag.radius_m[0], far + params.alpha_m)
    for row in range(1, 5):  # held circle, no centre velocity
        np.testing.assert_array_equal(diag.centre_ned_m[row], HELD_CENTRE)
        np.testing.assert_array_equal(new.held_centre_ned_m[row], HELD_CENTRE)
        assert float(diag.radius_m[row]) == 33.0
        np.testing.assert_array_equal(diag.centre_velocity_ned_mps[row], 0.0)


# --- predict_only ----------------------------------------------------------------------------


@pytest.mark.parametrize("model", [PAPER_MODEL, SURFACE_MODEL], ids=lambda m: m.name)
@pytest.mark.parametrize("steps", [1, 3, 17])
def test_predict_only_equals_repeated_single_predictions(model: TargetModel, steps: int) -> None:
    params = make_tracker_params(model=model)
    pm, pc = priors(model)
    state = initial_tracker_state(params, pm, pc, np.array([1.0, 2.0]))
    jumped = predict_only(params, state, steps)
    mean, cov = state.mean, state.covariance
    for _ in range(steps):
        mean, cov = dekf.predict(mean, cov, params.transition, params.process_noise)
    np.testing.assert_allclose(jumped.mean, mean, rtol=1e-12, atol=1e-12)
    # white-noise acceleration is discretised exactly: Q(nΔt) = Σ Fⁱ Q(Δt) Fⁱᵀ
    np.testing.assert_allclose(jumped.covariance, cov, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(
        jumped.gamma_rad, state.gamma_rad + steps * 0.1 * state.gamma_rate_rad_s, atol=1e-12
    )
    np.testing.assert_array_equal(jumped.held_centre_ned_m, state.held_centre_ned_m)
    with pytest.raises(ValueError, match="steps"):
        predict_only(params, state, 0)


def test_fuse_predict_control_rejects_nan_pose() -> None:
    params = make_tracker_params(model=PAPER_MODEL)
    pm, pc = priors(PAPER_MODEL)
    state = initial_tracker_state(params, pm, pc, np.asarray(1.0))
    state, msg = correct(params, state, np.full(3, np.nan), np.array([0.0, 0.0, -20.0]))
    msgs = InformationMessage(
        information_vector=msg.information_vector[None],
        information_matrix=msg.information_matrix[None],
    )
    common = (params, state, np.ones(1), msgs, np.zeros(0), np.zeros(0), np.zeros(0))
    with pytest.raises(NonFiniteInputError):
        fuse_predict_control(*common, np.asarray(0.0), np.array([np.nan, 0, 0]), np.eye(3), 0.0)
    with pytest.raises(NonFiniteInputError):
        fuse_predict_control(*common, np.asarray(0.0), np.zeros(3), np.full((3, 3), np.inf), 0.0)
    with pytest.raises(ValueError, match="t_s"):
        fuse_predict_control(*common, np.asarray(0.0), np.zeros(3), np.eye(3), math.nan)
    with pytest.raises(NonFiniteInputError):
        correct(params, state, np.full(3, 10.0), np.array([0.0, np.nan, 0.0]))
