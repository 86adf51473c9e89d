"""Scenario: everything a run needs, as frozen dataclasses, parsed from a TOML mapping.

Pure (no file I/O here: the shells read the file with :mod:`tomllib` and pass the mapping;
:func:`load_scenario` is the one convenience that reads a path). Unknown keys, wrong types and
non-physical values raise :class:`ScenarioError` with one line naming the key.

The defaults are the paper's Section IV in the fleet NED frame (docs/design.md §2–3).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from estimator.core.frames import DEFAULT_ORIGIN, GeodeticOrigin
from estimator.core.geometric_graph import random_geometric_adjacency
from estimator.core.initialiser import InitialiserParams, placeholder_prior
from estimator.core.models import target_model
from estimator.core.presets import PRESETS
from estimator.core.tracker import TrackerParams, make_tracker_params
from estimator.core.types import BoolArray, FloatArray

Vec3 = tuple[float, float, float]
Vec4 = tuple[float, float, float, float]
CaseName = Literal["sync", "spread"]
InitialState = Literal["paper", "paper_safe"]


#: Largest search disc radius (m) for prior = "none".
MAX_SEARCH_RADIUS_M = 500.0


class ScenarioError(ValueError):
    """A scenario file or override is invalid; the message is one line naming the key."""


def _positive(key: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise ScenarioError(f"{key} must be > 0, got {value}")


# --- sections -----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class SensorConfig:
    """Range sensor, eq. (4): noise σ (m), measurement interval (s), dropout, max range."""

    sigma_m: float = 10.0
    interval_s: float = 2.0
    dropout_probability: float = 0.0
    max_range_m: float = math.inf
    #: Share of ranges replaced by a multipath outlier (true range + U(min, max) m); 0 = none.
    outlier_probability: float = 0.0
    #: Smallest excess of an outlier range over the true range (m).
    outlier_min_m: float = 50.0
    #: Largest excess of an outlier range over the true range (m).
    outlier_max_m: float = 200.0

    def __post_init__(self) -> None:
        _positive("sensor.sigma_m", self.sigma_m)
        _positive("sensor.interval_s", self.interval_s)
        if not 0.0 <= self.dropout_probability < 1.0:
            raise ScenarioError("sensor.dropout_probability must be in [0, 1)")
        if not self.max_range_m > 0:
            raise ScenarioError("sensor.max_range_m must be > 0")
        if not 0.0 <= self.outlier_probability < 1.0:
            raise ScenarioError("sensor.outlier_probability must be in [0, 1)")
        if not (
            math.isfinite(self.outlier_min_m)
            and math.isfinite(self.outlier_max_m)
            and 0.0 <= self.outlier_min_m <= self.outlier_max_m
        ):
            raise ScenarioError("sensor.outlier_min_m/outlier_max_m must be 0 <= min <= max")


@dataclass(frozen=True, slots=True, kw_only=True)
class FilterConfig:
    """DEKF settings (Algorithm 1) and the target priors, in NED (paper values converted)."""

    target_model: Literal["paper", "surface"] = "paper"
    q_tilde: float = 0.05**2
    convergence_sigma_m: float = 30.0
    #: Prior means per target, [n, e, d, vn, ve, vd]; the paper's q̂₀ with vd = +0.1 (NED).
    prior_mean_ned: tuple[tuple[float, ...], ...] = (
        (5.0, 0.0, 0.0, 0.2, 0.2, 0.1),
        (15.0, 10.0, 0.0, 0.2, 0.2, 0.1),
        (-10.0, 15.0, 0.0, 0.2, 0.2, 0.1),
    )
    #: P₀ diagonal [n, e, d, vn, ve, vd] (paper: diag{100, 100, 100, 1, 1, 0.1}).
    prior_variance_ned: tuple[float, ...] = (100.0, 100.0, 100.0, 1.0, 1.0, 0.1)
    #: Robust range correction: none (paper), χ² gate on the NIS, or Huber weights.
    robust: Literal["none", "gate", "huber"] = "none"
    #: NIS ν²/S above which robust = "gate" drops a range (9 = 3σ).
    gate_nis: float = 9.0
    #: Huber threshold k (innovation σ) beyond which robust = "huber" weights a range k/|ν/√S|.
    huber_k: float = 1.5
    #: Fusion: "paper" (Algorithm 1) or "hybrid" (own ranges' information × N before fusion:
    #: hybrid consensus with one round, the centralised correction on a complete graph).
    fusion: Literal["paper", "hybrid"] = "paper"
    #: Linearisations of the range correction: 1 = EKF (paper), > 1 = iterated EKF.
    iterations: int = 1
    #: Target prior: "given" (``prior_mean_ned``/``prior_variance_ned``) or "none" (search the
    #: disc below and initialise each track from the tracker's own ranges, :mod:`initialiser`).
    prior: Literal["given", "none"] = "given"
    #: Centre [north, east] (m) of the disc the vessels are in, with prior = "none".
    search_centre_ne_m: tuple[float, ...] = (0.0, 0.0)
    #: Radius (m) of that disc (at most 500 m); the search circle adds control.alpha_m.
    search_radius_m: float = 300.0
    #: Horizontal σ (m) of a track's fit at which it is handed over to the EKF.
    handover_sigma_m: float = 40.0
    #: Length (s) of the window of own ranges the fit uses.
    init_window_s: float = 60.0

    def __post_init__(self) -> None:
        if self.prior not in ("given", "none"):
            raise ScenarioError("filter.prior must be 'given' or 'none'")
        if len(self.search_centre_ne_m) != 2 or not all(
            math.isfinite(x) for x in self.search_centre_ne_m
        ):
            raise ScenarioError("filter.search_centre_ne_m must be [north, east] in metres")
        if not (
            isinstance(self.search_radius_m, int | float)
            and math.isfinite(self.search_radius_m)
            and 0 < self.search_radius_m <= MAX_SEARCH_RADIUS_M
        ):
            raise ScenarioError(
                f"filter.search_radius_m must be in (0, {MAX_SEARCH_RADIUS_M:g}] m, "
                f"got {self.search_radius_m}"
            )
        _positive("filter.handover_sigma_m", self.handover_sigma_m)
        _positive("filter.init_window_s", self.init_window_s)
        if self.target_model not in ("paper", "surface"):
            raise ScenarioError("filter.target_model must be 'paper' or 'surface'")
        if self.robust not in ("none", "gate", "huber"):
            raise ScenarioError("filter.robust must be 'none', 'gate' or 'huber'")
        if self.fusion not in ("paper", "hybrid"):
            raise ScenarioError("filter.fusion must be 'paper' or 'hybrid'")
        if not (isinstance(self.iterations, int) and 1 <= self.iterations <= 20):
            raise ScenarioError("filter.iterations must be an integer from 1 to 20")
        _positive("filter.gate_nis", self.gate_nis)
        _positive("filter.huber_k", self.huber_k)
        _positive("filter.q_tilde", self.q_tilde)
        _positive("filter.convergence_sigma_m", self.convergence_sigma_m)
        if not self.prior_mean_ned:
            raise ScenarioError("filter.prior_mean_ned needs one entry per vessel")
        for row in self.prior_mean_ned:
            if len(row) != 6 or not all(math.isfinite(x) for x in row):
                raise ScenarioError("filter.prior_mean_ned entries must be 6 finite numbers")
        if len(self.prior_variance_ned) != 6 or not all(
            math.isfinite(x) and x > 0 for x in self.prior_variance_ned
        ):
            raise ScenarioError("filter.prior_variance_ned must be 6 positive numbers")


@dataclass(frozen=True, slots=True, kw_only=True)
class ControlConfig:
    """Pursuit and consensus law (eq. 9–17); open values from docs/design.md §3."""

    epsilon_body_m: Vec3 = (-1.0, -1.0, 0.0)
    omega_bar_rad_s: float = 0.1
    k_p: Vec3 = (0.5, 0.5, 0.5)
    k_c: float = 0.5
    k_gamma: float = 1.0
    alpha_m: float = 10.0
    r_z_m: float = 20.0
    gamma_dynamics: Literal["normalised", "literal"] = "normalised"
    literal_substep_max: float = 0.5
    centre_method: Literal["mean", "hull_centroid", "min_circle"] = "mean"
    #: κ of the circle margin α(k) = α_m + κ·σ_h(k), σ_h the largest horizontal σ (0 = paper).
    margin_sigma_gain: float = 0.0
    #: Lower ω̄ so that ω̄·r ≤ 0.8·v_max (the slot stays flyable on a large circle).
    feasible_omega: bool = False

    def __post_init__(self) -> None:
        if self.epsilon_body_m[0] == 0:
            raise ScenarioError(
                "control.epsilon_body_m: ε₁ must be non-zero (Δ of eq. 17 needs full row rank)"
            )
        for name in ("k_c", "k_gamma", "literal_substep_max"):
            _positive(f"control.{name}", getattr(self, name))
        if any(not (math.isfinite(k) and k > 0) for k in self.k_p):
            raise ScenarioError("control.k_p must be 3 positive gains")
        if not (math.isfinite(self.alpha_m) and self.alpha_m >= 0):
            raise ScenarioError("control.alpha_m must be >= 0")
        if not (math.isfinite(self.margin_sigma_gain) and self.margin_sigma_gain >= 0):
            raise ScenarioError("control.margin_sigma_gain must be >= 0")
        if self.gamma_dynamics not in ("normalised", "literal"):
            raise ScenarioError("control.gamma_dynamics must be 'normalised' or 'literal'")
        if self.centre_method not in ("mean", "hull_centroid", "min_circle"):
            raise ScenarioError(
                "control.centre_method must be 'mean', 'hull_centroid' or 'min_circle'"
            )


@dataclass(frozen=True, slots=True, kw_only=True)
class UnicycleConfig:
    """Input limits of eq. (1): u = [v (m/s), p, q, r (rad/s)]."""

    u_min: Vec4 = (0.0, -1.0, -1.0, -1.0)
    u_max: Vec4 = (10.0, 1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        if any(lo > hi for lo, hi in zip(self.u_min, self.u_max, strict=True)):
            raise ScenarioError("unicycle.u_min must be <= unicycle.u_max")


@dataclass(frozen=True, slots=True, kw_only=True)
class MultirotorConfig:
    """Multirotor velocity-path model limits (vehicle_sim.core.multirotor)."""

    time_constant_s: float = 0.4
    max_horizontal_speed_mps: float = 10.0
    max_vertical_speed_mps: float = 3.0
    max_acceleration_mps2: float = 5.0
    max_yaw_rate_rad_s: float = 1.0

    def __post_init__(self) -> None:
        for f in fields(self):
            _positive(f"multirotor.{f.name}", getattr(self, f.name))


@dataclass(frozen=True, slots=True, kw_only=True)
class GraphConfig:
    """Communication graph: complete, ring, path, explicit edges (sysid pairs), or geometric
    (a seeded, connected random geometric graph, :mod:`geometric_graph`)."""

    kind: Literal["complete", "ring", "path", "edges", "geometric"] = "complete"
    edges: tuple[tuple[int, int], ...] = ()
    #: kind = "geometric": link reach as a fraction of the unit square's side, in (0, √2].
    radius: float = 0.3
    #: kind = "geometric": the seed of the points (the same seed, the same graph).
    seed: int = 0

    def __post_init__(self) -> None:
        if self.kind not in ("complete", "ring", "path", "edges", "geometric"):
            raise ScenarioError("graph.kind must be complete, ring, path, edges or geometric")
        if self.kind == "edges" and not self.edges:
            raise ScenarioError("graph.edges is required when graph.kind = 'edges'")
        if not (
            isinstance(self.radius, int | float)
            and math.isfinite(self.radius)
            and 0 < self.radius <= math.sqrt(2.0)
        ):
            raise ScenarioError(f"graph.radius must be in (0, 1.414], got {self.radius}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ScenarioError(f"graph.seed must be an integer >= 0, got {self.seed!r}")


@dataclass(frozen=True, slots=True, kw_only=True)
class VesselConfig:
    """One vessel (truth), pure data; vehicle_sim turns it into a motion model.

    kind ``sinusoid``: q(t) = offset + amplitude·sin(ω t) + velocity·t (the paper's eq. 18–19);
    ``waypoints``: straight legs at ``speed_mps``; ``constant_velocity``: eq. (2) with noise.
    """

    id: int
    kind: Literal["sinusoid", "waypoints", "constant_velocity"] = "sinusoid"
    offset_ned_m: Vec3 = (0.0, 0.0, 0.0)
    amplitude_ned_m: Vec3 = (0.0, 0.0, 0.0)
    angular_rate_rad_s: float = 0.0
    velocity_ned_mps: Vec3 = (0.0, 0.0, 0.0)
    waypoints_ned_m: tuple[Vec3, ...] = ()
    speed_mps: float = 1.0
    loop: bool = False
    process_noise_q_tilde: float = 0.0

    def __post_init__(self) -> None:
        if self.id < 1:
            raise ScenarioError("vessels.id must be >= 1")
        if self.kind not in ("sinusoid", "waypoints", "constant_velocity"):
            raise ScenarioError("vessels.kind must be sinusoid, waypoints or constant_velocity")
        if self.kind == "waypoints" and len(self.waypoints_ned_m) < 1:
            raise ScenarioError("vessels.waypoints_ned_m needs at least one waypoint")
        if self.kind == "waypoints":
            _positive("vessels.speed_mps", self.speed_mps)
        if self.process_noise_q_tilde < 0:
            raise ScenarioError("vessels.process_noise_q_tilde must be >= 0")


@dataclass(frozen=True, slots=True, kw_only=True)
class TrackerStateConfig:
    """An explicit initial tracker state: NED position, attitude [φ, θ, ψ], γ(0)."""

    position_ned_m: Vec3
    attitude_rad: Vec3 = (0.0, 0.0, 0.0)
    gamma_rad: float = 0.0


def _paper_vessels(case: CaseName) -> tuple[VesselConfig, ...]:
    """Eq. (18) (sync) and eq. (19) (spread) in NED (paper h = 0, so down = 0)."""
    w = 0.01
    if case == "sync":
        rows = [((0, 0), (30, 0), (0, 0.1)), ((10, 10), (30, 0), (0, 0.1)),
                ((-10, 10), (30, 0), (0, 0.1))]  # fmt: skip
    else:
        rows = [((0, 0), (30, 0), (0, -0.1)), ((10, 10), (20, 0), (0, 0.15)),
                ((-10, 10), (-30, 0), (0, 0.1))]  # fmt: skip
    return tuple(
        VesselConfig(
            id=j + 1,
            kind="sinusoid",
            offset_ned_m=(float(o[0]), float(o[1]), 0.0),
            amplitude_ned_m=(float(a[0]), float(a[1]), 0.0),
            angular_rate_rad_s=w,
            velocity_ned_mps=(float(v[0]), float(v[1]), 0.0),
        )
        for j, (o, a, v) in enumerate(rows)
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class Scenario:
    """A whole run: world (vessels, sensor), fleet (trackers, graph), estimator and law."""

    name: str = "spread"
    fleet: str = "default"
    epoch_unix_s: float = 1_767_225_600.0  # 2026-01-01T00:00:00Z
    origin: GeodeticOrigin = DEFAULT_ORIGIN
    duration_s: float = 200.0
    dt_s: float = 0.1
    trackers: int = 3
    initial_state: InitialState = "paper"
    tracker_states: tuple[TrackerStateConfig, ...] = ()
    vessels: tuple[VesselConfig, ...] = field(default_factory=lambda: _paper_vessels("spread"))
    sensor: SensorConfig = SensorConfig()
    filter: FilterConfig = FilterConfig()
    control: ControlConfig = ControlConfig()
    unicycle: UnicycleConfig = UnicycleConfig()
    multirotor: MultirotorConfig = MultirotorConfig()
    graph: GraphConfig = GraphConfig()

    def __post_init__(self) -> None:
        _positive("dt_s", self.dt_s)
        _positive("duration_s", self.duration_s)
        if self.trackers < 1:
            raise ScenarioError("trackers must be >= 1")
        if self.initial_state not in ("paper", "paper_safe"):
            raise ScenarioError("initial_state must be 'paper' or 'paper_safe'")
        ratio = self.sensor.interval_s / self.dt_s
        if self.sensor.interval_s < self.dt_s - 1e-12:
            raise ScenarioError("sensor.interval_s must be >= dt_s")
        if abs(ratio - round(ratio)) > 1e-9:
            raise ScenarioError("sensor.interval_s must be a whole multiple of dt_s")
        if not self.vessels:
            raise ScenarioError("vessels: at least one vessel is required")
        ids = [v.id for v in self.vessels]
        if len(set(ids)) != len(ids):
            raise ScenarioError("vessels.id must be unique")
        if len(self.filter.prior_mean_ned) != len(self.vessels):
            raise ScenarioError(
                f"filter.prior_mean_ned has {len(self.filter.prior_mean_ned)} entries for "
                f"{len(self.vessels)} vessels"
            )
        if self.filter.prior == "none" and self.filter.init_window_s < 8 * self.sensor.interval_s:
            raise ScenarioError("filter.init_window_s must hold at least 8 sensor intervals")
        if self.tracker_states and len(self.tracker_states) < self.trackers:
            raise ScenarioError("tracker_states must list at least `trackers` entries")
        for a, b in self.graph.edges:
            if not (1 <= a <= self.trackers and 1 <= b <= self.trackers and a != b):
                raise ScenarioError(
                    f"graph.edges: bad edge [{a}, {b}] for {self.trackers} trackers"
                )
        if self.graph.kind == "geometric":
            try:
                random_geometric_adjacency(self.trackers, self.graph.radius, self.graph.seed)
            except ValueError as exc:
                raise ScenarioError(str(exc)) from None
        if not (1 <= len(self.fleet) <= 32 and all(c.isalnum() or c in "_-" for c in self.fleet)):
            raise ScenarioError("fleet must be 1-32 characters of A-Z a-z 0-9 _ -")

    @property
    def steps(self) -> int:
        """Number of filter steps after t = 0 (samples are 0 … steps)."""
        return round(self.duration_s / self.dt_s)

    @property
    def measurement_every(self) -> int:
        """Filter steps between two range measurements."""
        return round(self.sensor.interval_s / self.dt_s)


def paper_scenario(case: CaseName = "spread", trackers: int = 3, **overrides: Any) -> Scenario:
    """The paper's Section IV scenario for ``case`` ('sync' or 'spread') and N trackers."""
    if case not in ("sync", "spread"):
        raise ScenarioError("case must be 'sync' or 'spread'")
    return Scenario(name=case, trackers=trackers, vessels=_paper_vessels(case), **overrides)


# --- initial states (docs/design.md §3) -------------------------------------------------------

#: The paper's p₀ = [x, y, h, φ, θ, ψ] (third entry read as height) and γ(0).
PAPER_TRACKERS: tuple[tuple[tuple[float, ...], float], ...] = (
    ((55.0, -60.0, 25.0, math.pi, 0.0, 0.0), 5.49),
    ((80.0, 35.0, -50.0, -math.pi / 4, 0.0, math.pi / 2), 4.71),
    ((-70.0, 75.0, -4.0, 0.0, 0.0, 0.0), 4.0),
)


def initial_tracker_states(
    scenario: Scenario, initial_state: InitialState | None = None
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Initial (position_ned_m (N,3), attitude_rad (N,3), gamma_rad (N,)) of the trackers.

    ``paper``: the paper's values literally (height h → down = −h; tracker 1 starts with φ = π).
    ``paper_safe``: same north, east, ψ; height max(h, 10 m); φ = θ = 0. Trackers beyond the
    paper's three (without explicit ``tracker_states``) start evenly on a 90 m circle at 20 m.
    """
    mode = initial_state or scenario.initial_state
    n = scenario.trackers
    pos = np.zeros((n, 3))
    att = np.zeros((n, 3))
    gam = np.zeros(n)
    for i in range(n):
        if scenario.tracker_states:
            ts = scenario.tracker_states[i]
            pos[i], att[i], gam[i] = ts.position_ned_m, ts.attitude_rad, ts.gamma_rad
            continue
        if i < len(PAPER_TRACKERS):
            (x, y, h, phi, theta, psi), g0 = PAPER_TRACKERS[i]
        else:
            ang = 2 * math.pi * i / n
            x, y, h, phi, theta, psi, g0 = 90 * math.cos(ang), 90 * math.sin(ang), 20, 0, 0, 0, 4
        if mode == "paper_safe":
            h, phi, theta = max(h, 10.0), 0.0, 0.0
        pos[i] = (x, y, -h)
        att[i] = (phi, theta, psi)
        gam[i] = g0
    return pos, att, gam


def tracker_params(scenario: Scenario) -> TrackerParams:
    """The core's TrackerParams for this scenario."""
    c, f = scenario.control, scenario.filter
    return make_tracker_params(
        model=target_model(f.target_model),
        dt_s=scenario.dt_s,
        range_sigma_m=scenario.sensor.sigma_m,
        q_tilde=f.q_tilde,
        epsilon_body_m=c.epsilon_body_m,
        k_p=c.k_p,
        k_c=c.k_c,
        k_gamma=c.k_gamma,
        omega_bar_rad_s=c.omega_bar_rad_s,
        alpha_m=c.alpha_m,
        r_z_m=c.r_z_m,
        u_min=scenario.unicycle.u_min,
        u_max=scenario.unicycle.u_max,
        gamma_dynamics=c.gamma_dynamics,
        literal_substep_max=c.literal_substep_max,
        centre_method=c.centre_method,
        convergence_sigma_m=f.convergence_sigma_m,
        margin_sigma_gain=c.margin_sigma_gain,
        feasible_omega=c.feasible_omega,
        robust=f.robust,
        gate_nis=f.gate_nis,
        huber_k=f.huber_k,
        measurement_scale=measurement_scale(scenario),
        iterations=f.iterations,
    )


def measurement_scale(scenario: Scenario) -> float:
    """ω, the gain on a tracker's own ranges' information: N with hybrid fusion, else 1."""
    return float(scenario.trackers) if scenario.filter.fusion == "hybrid" else 1.0


def apply_preset(scenario: Scenario, name: str) -> Scenario:
    """``scenario`` with the values of the named estimation preset (:mod:`presets`)."""
    if not isinstance(name, str):
        raise ScenarioError(f"preset must be a string, got {type(name).__name__}")
    if name not in PRESETS:
        raise ScenarioError(f"preset must be one of {', '.join(PRESETS)}, got {name!r}")
    return scenario_from_mapping(PRESETS[name], base=scenario)


def target_priors(scenario: Scenario) -> tuple[FloatArray, FloatArray]:
    """Prior mean (M, n) and covariance (M, n, n) for the scenario's target model.

    With ``filter.prior = "none"`` the vague placeholder tracks of :mod:`initialiser`.
    """
    model = target_model(scenario.filter.target_model)
    init = initialiser_params(scenario)
    if init is not None:
        return placeholder_prior(
            model, init, np.asarray(scenario.filter.prior_variance_ned), len(scenario.vessels)
        )
    return model.from_paper_prior(
        np.asarray(scenario.filter.prior_mean_ned), np.asarray(scenario.filter.prior_variance_ned)
    )


def initialiser_params(scenario: Scenario) -> InitialiserParams | None:
    """The track initialiser's settings with ``filter.prior = "none"``, else None."""
    f = scenario.filter
    if f.prior != "none":
        return None
    return InitialiserParams(
        search_centre_ne_m=(float(f.search_centre_ne_m[0]), float(f.search_centre_ne_m[1])),
        search_radius_m=f.search_radius_m,
        range_sigma_m=scenario.sensor.sigma_m,
        window_epochs=max(8, round(f.init_window_s / scenario.sensor.interval_s)),
        handover_sigma_m=f.handover_sigma_m,
    )


def search_radius_flown_m(scenario: Scenario) -> float:
    """Radius (m) of the search circle: the search disc's radius plus the margin α."""
    return scenario.filter.search_radius_m + scenario.control.alpha_m


def adjacency(graph: GraphConfig, n: int) -> BoolArray:
    """Symmetric boolean adjacency (n, n) of the communication graph (no self loops)."""
    adj = np.zeros((n, n), dtype=bool)
    if graph.kind == "complete":
        adj[:] = True
    elif graph.kind in ("ring", "path"):
        for i in range(n - 1):
            adj[i, i + 1] = adj[i + 1, i] = True
        if graph.kind == "ring" and n > 2:
            adj[0, n - 1] = adj[n - 1, 0] = True
    elif graph.kind == "geometric":
        adj = random_geometric_adjacency(n, graph.radius, graph.seed)
    else:
        for a, b in graph.edges:
            if a <= n and b <= n:
                adj[a - 1, b - 1] = adj[b - 1, a - 1] = True
    np.fill_diagonal(adj, False)
    return adj


# --- parsing ---------------------------------------------------------------------------------

_SECTIONS: dict[str, type] = {
    "sensor": SensorConfig,
    "filter": FilterConfig,
    "control": ControlConfig,
    "unicycle": UnicycleConfig,
    "multirotor": MultirotorConfig,
    "graph": GraphConfig,
}


def scenario_from_mapping(data: Mapping[str, Any], base: Scenario | None = None) -> Scenario:
    """Build a Scenario from a TOML-like mapping; keys absent keep the base's (paper) values.

    A top-level ``case = "sync" | "spread"`` selects the paper's vessels (and name) as a base;
    a top-level ``preset = NAME`` (:mod:`presets`) then sets its option set on that base, which
    the mapping's other keys override.
    """
    data = dict(data)
    case = data.pop("case", None)
    if case is not None:
        if case not in ("sync", "spread"):
            raise ScenarioError("case must be 'sync' or 'spread'")
        base = paper_scenario(case)
    base = base or Scenario()
    preset = data.pop("preset", None)
    if preset is not None:
        base = apply_preset(base, preset)
    kwargs: dict[str, Any] = {}
    top = {f.name: f for f in fields(Scenario)}
    for key, value in data.items():
        if key not in top:
            raise ScenarioError(f"unknown key '{key}'")
        if key in _SECTIONS:
            if not isinstance(value, Mapping):
                raise ScenarioError(f"{key} must be a table")
            kwargs[key] = _build(_SECTIONS[key], value, key, getattr(base, key))
        elif key == "origin":
            if not isinstance(value, Mapping):
                raise ScenarioError("origin must be a table")
            kwargs[key] = _build(GeodeticOrigin, value, "origin", base.origin)
        elif key == "vessels":
            kwargs[key] = tuple(
                _build(VesselConfig, v, "vessels", None) for v in _tables(key, value)
            )
        elif key == "tracker_states":
            kwargs[key] = tuple(
                _build(TrackerStateConfig, v, key, None) for v in _tables(key, value)
            )
        else:
            kwargs[key] = _coerce(key, value, top[key].type)
    try:
        return replace(base, **kwargs)
    except ScenarioError:
        raise
    except (TypeError, ValueError) as exc:
        raise ScenarioError(str(exc).splitlines()[0]) from None


def load_scenario(path: str | Path) -> Scenario:
    """Read a TOML scenario file (one-line ScenarioError on any problem)."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ScenarioError(f"scenario file not found: {p}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{p}: invalid TOML: {exc}") from None
    scenario = scenario_from_mapping(data)
    if "name" not in data and "case" not in data:
        scenario = replace(scenario, name=p.stem)
    return scenario


def _tables(key: str, value: Any) -> list[Mapping[str, Any]]:
    if not isinstance(value, list) or not all(isinstance(v, Mapping) for v in value):
        raise ScenarioError(f"{key} must be an array of tables ([[{key}]])")
    return value


def _build(cls: type, value: Mapping[str, Any], prefix: str, base: Any) -> Any:
    known = {f.name: f for f in fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, item in value.items():
        if key not in known:
            raise ScenarioError(f"unknown key '{prefix}.{key}'")
        kwargs[key] = _coerce(f"{prefix}.{key}", item, known[key].type)
    try:
        return replace(base, **kwargs) if base is not None else cls(**kwargs)
    except ScenarioError:
        raise
    except TypeError as exc:
        missing = str(exc).split("argument")[-1].strip(": '")
        raise ScenarioError(f"{prefix}: missing required key {missing}") from None
    except ValueError as exc:
        raise ScenarioError(f"{prefix}: {str(exc).splitlines()[0]}") from None


def _coerce(key: str, value: Any, annotation: Any) -> Any:
    """Check a TOML value against a field annotation (given as a string, PEP 563)."""
    ann = str(annotation).replace(" ", "")
    if ann == "float":
        return _number(key, value)
    if ann == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{key} must be an integer, got {type(value).__name__}")
        return value
    if ann == "bool":
        if not isinstance(value, bool):
            raise ScenarioError(f"{key} must be true or false, got {type(value).__name__}")
        return value
    if ann == "str" or ann.startswith("Literal") or ann in ("InitialState",):
        if not isinstance(value, str):
            raise ScenarioError(f"{key} must be a string, got {type(value).__name__}")
        return value
    if ann in ("Vec3", "Vec4"):
        return _vector(key, value, 3 if ann == "Vec3" else 4)
    if ann == "tuple[float,...]":
        return _vector(key, value, None)
    if ann in ("tuple[tuple[float,...],...]", "tuple[Vec3,...]"):
        if not isinstance(value, list):
            raise ScenarioError(f"{key} must be a list of lists of numbers")
        size = 3 if "Vec3" in ann else None
        return tuple(_vector(key, row, size) for row in value)
    if ann == "tuple[tuple[int,int],...]":
        if not isinstance(value, list) or not all(
            isinstance(e, list) and len(e) == 2 and all(isinstance(x, int) for x in e)
            for e in value
        ):
            raise ScenarioError(f"{key} must be a list of [sysid, sysid] pairs")
        return tuple((int(a), int(b)) for a, b in value)
    raise ScenarioError(f"{key}: cannot be set from a scenario file")  # pragma: no cover


def _number(key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ScenarioError(f"{key} must be a number, got {type(value).__name__}")
    if isinstance(value, float) and math.isnan(value):
        raise ScenarioError(f"{key} must not be NaN")
    return float(value)


def _vector(key: str, value: Any, size: int | None) -> tuple[float, ...]:
    if not isinstance(value, list):
        raise ScenarioError(f"{key} must be a list of numbers, got {type(value).__name__}")
    if size is not None and len(value) != size:
        raise ScenarioError(f"{key} must have {size} numbers, got {len(value)}")
    out = tuple(_number(key, v) for v in value)
    if not all(math.isfinite(x) for x in out):
        raise ScenarioError(f"{key} must be finite")
    return out
