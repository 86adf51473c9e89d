"""Benchmark: µs per (tracker, target) DEKF step, single pair and batched, next to filterpy.

One DEKF step per (tracker, target) is Algorithm 1 for one filter step with a range every step:
``dekf.correct`` (lines 6–11) → ``dekf.fuse`` with the tracker's Metropolis weights over a
complete graph (lines 15–16) → ``dekf.state_form`` (line 17) → ``dekf.predict_constant_velocity``
(lines 19–21, the block form the tracker step uses; equal to ``dekf.predict`` to 1e-12).
Only the public functions of :mod:`estimator.core.dekf` are called, so the figures follow the
core as it is optimised.

The reference is filterpy's ``ExtendedKalmanFilter`` (``pip install 'hullwatch[bench]'``):
one ``predict`` + ``update`` of a single 6-state constant-velocity filter with the same F, Q,
R = σ² and a range measurement, on the same data. filterpy has no batching, so its cost per
pair is its single-filter cost; the aim is ≥ 50× faster per pair when batched.

BLAS runs on one thread (``OPENBLAS_NUM_THREADS`` and its kin default to 1 here; set them to
change it): filterpy's 6 × 6 products never use more, and the fusion's one matrix product per
step then costs the same on an idle machine as on a busy one, where BLAS threads waiting for a
core they do not get made it many times slower. The compiled kernels
(:mod:`estimator.core.compiled`, ``pip install 'hullwatch[fast]'``) are used when numba is
importable; ``HULLWATCH_COMPILED=0`` measures the numpy path.

This is a benchmark, not a test: it prints figures (and writes them with ``--json``) and exits
0 unless it crashes.

Usage::

    python benchmarks/bench_dekf.py [--quick] [--trackers N] [--targets M] [--clock wall|cpu]
                                    [--json PATH]
"""

from __future__ import annotations

import os

# Before numpy is imported: its BLAS reads these once (see the module docstring).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import gc  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from estimator.core import compiled, dekf  # noqa: E402
from estimator.core.models import PAPER_MODEL, TargetModel  # noqa: E402
from estimator.core.types import FloatArray  # noqa: E402

#: Section IV values: Δt, σ, q̃ and the prior variances (NED), as estimator.core.scenario defaults.
DT_S = 0.1
RANGE_SIGMA_M = 10.0
Q_TILDE = 0.05**2
PRIOR_VARIANCE_NED = (100.0, 100.0, 100.0, 1.0, 1.0, 0.1)
#: The aim: filterpy µs / our µs per pair when batched.
AIM_RATIO = 50.0
SANITY_TOLERANCE_M = 1e-6
#: Alternating rounds of the batched DEKF and filterpy (see main).
ROUNDS = 4


@dataclass(frozen=True, slots=True, kw_only=True)
class Repetitions:
    """How many timed calls (after ``warmup`` untimed ones) each figure takes."""

    single: int
    batched: int
    filterpy: int
    warmup_single: int
    warmup_batched: int

    def __post_init__(self) -> None:
        for name in ("single", "batched", "filterpy"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        for name in ("warmup_single", "warmup_batched"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0")


FULL = Repetitions(single=2000, batched=20, filterpy=2000, warmup_single=100, warmup_batched=3)
QUICK = Repetitions(single=200, batched=3, filterpy=200, warmup_single=20, warmup_batched=1)


@dataclass(frozen=True, slots=True, kw_only=True)
class Data:
    """Ranges from N trackers to M targets over K steps, and the filter's prior.

    Shapes: ranges_m (K, N, M), tracker_position_ned_m (K, N, 3), prior_mean (M, 6),
    prior_covariance (M, 6, 6).
    """

    ranges_m: FloatArray
    tracker_position_ned_m: FloatArray
    prior_mean: FloatArray
    prior_covariance: FloatArray


@dataclass(frozen=True, slots=True, kw_only=True)
class Timing:
    """Per-call times of one figure, in µs per (tracker, target) pair."""

    samples_us: FloatArray
    pairs: int
    #: (repetitions, len(PHASES)) µs per pair in each phase of the DEKF step, if recorded.
    phase_samples_us: FloatArray | None = None

    @property
    def median_us(self) -> float:
        return float(np.median(self.samples_us))

    @property
    def p90_us(self) -> float:
        return float(np.percentile(self.samples_us, 90))

    def phase_medians_us(self) -> dict[str, float] | None:
        if self.phase_samples_us is None:
            return None
        medians = np.median(self.phase_samples_us, axis=0)
        return {name: float(m) for name, m in zip(PHASES, medians, strict=True)}

    def as_json(self) -> dict[str, Any]:
        return {
            "median_us": self.median_us,
            "p90_us": self.p90_us,
            "repetitions": int(self.samples_us.size),
            "pairs_per_call": self.pairs,
            "phase_median_us": self.phase_medians_us(),
        }


def make_data(n_trackers: int, n_targets: int, n_steps: int, rng: np.random.Generator) -> Data:
    """Constant-velocity vessels on the surface and trackers circling at 20 m, ranges eq. (4)."""
    F = PAPER_MODEL.transition_matrix(DT_S)
    state = np.zeros((n_targets, 6))
    state[:, :2] = rng.uniform(-100.0, 100.0, size=(n_targets, 2))
    state[:, 3:5] = rng.uniform(-1.0, 1.0, size=(n_targets, 2))
    phase = rng.uniform(0.0, 2.0 * np.pi, size=n_trackers)
    t_s = DT_S * np.arange(n_steps)
    angle = phase[None, :] + 0.1 * t_s[:, None]  # ω̄ = 0.1 rad/s
    trackers = np.stack(
        [150.0 * np.cos(angle), 150.0 * np.sin(angle), np.full_like(angle, -20.0)], axis=-1
    )
    ranges = np.empty((n_steps, n_trackers, n_targets))
    truth = state
    for k in range(n_steps):
        diff = truth[None, :, :3] - trackers[k, :, None, :]
        ranges[k] = np.linalg.norm(diff, axis=-1)
        truth = truth @ F.T
    ranges += RANGE_SIGMA_M * rng.standard_normal(ranges.shape)
    variance = np.asarray(PRIOR_VARIANCE_NED)
    prior_mean = state + np.sqrt(variance) * rng.standard_normal(state.shape)
    prior_cov = np.broadcast_to(np.diag(variance), (n_targets, 6, 6)).copy()
    return Data(
        ranges_m=ranges,
        tracker_position_ned_m=trackers,
        prior_mean=prior_mean,
        prior_covariance=prior_cov,
    )


PHASES = ("correct", "fuse", "state_form", "predict")
#: The clock every sample is read from: wall time by default, CPU time with ``--clock cpu``
#: (steadier on a machine others load: a step waiting for a core is not counted).
CLOCK: list[Callable[[], float]] = [time.perf_counter]


def dekf_step(
    model: TargetModel,
    mean: FloatArray,
    covariance: FloatArray,
    ranges_m: FloatArray,
    tracker_position_ned_m: FloatArray,
    weights: FloatArray,
    F: FloatArray,
    Q: FloatArray,
    phase_s: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """One DEKF step for all (tracker, target) pairs: x̂_{k|k-1} → (x̂_{k|k}, x̂_{k+1|k}, P_{k+1|k}).

    mean (N, M, 6), covariance (N, M, 6, 6), ranges (N, M), positions (N, 3), weights (N, N).
    If ``phase_s`` (4,) is given, the seconds spent in each of :data:`PHASES` are written to it.
    """
    t0 = CLOCK[0]()
    z, omega = dekf.correct(
        model, mean, covariance, ranges_m, tracker_position_ned_m, RANGE_SIGMA_M
    )
    t1 = CLOCK[0]()
    z, omega = dekf.fuse(weights, z, omega)
    t2 = CLOCK[0]()
    posterior_mean, posterior_cov = dekf.state_form(z, omega)
    t3 = CLOCK[0]()
    mean_next, cov_next = dekf.predict_constant_velocity(posterior_mean, posterior_cov, DT_S, 3, Q)
    if phase_s is not None:
        phase_s[:] = (t1 - t0, t2 - t1, t3 - t2, CLOCK[0]() - t3)
    return posterior_mean, mean_next, cov_next


def complete_graph_weights(n_trackers: int) -> FloatArray:
    """Metropolis weights (N, N) of the complete graph on N trackers (1/N everywhere)."""
    adjacency = ~np.eye(n_trackers, dtype=bool)
    return dekf.metropolis_weights(adjacency)


def timed(step: Callable[[int], None], warmup: int, repetitions: int) -> FloatArray:
    """Seconds per call of ``step(k)`` for k = warmup … warmup + repetitions − 1, gc disabled."""
    for k in range(warmup):
        step(k)
    samples = np.empty(repetitions)
    gc_was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        for i in range(repetitions):
            t0 = CLOCK[0]()
            step(warmup + i)
            samples[i] = CLOCK[0]() - t0
    finally:
        if gc_was_enabled:
            gc.enable()
    return samples


def time_dekf(data: Data, warmup: int, repetitions: int) -> Timing:
    """Time :func:`dekf_step` on ``data`` (all its trackers and targets per call)."""
    model = PAPER_MODEL
    F = model.transition_matrix(DT_S)
    Q = model.process_noise(DT_S, Q_TILDE)
    n_trackers, n_targets = data.ranges_m.shape[1:]
    weights = complete_graph_weights(n_trackers)
    shape = (n_trackers, *data.prior_mean.shape)
    mean = np.broadcast_to(data.prior_mean, shape).copy()
    cov = np.broadcast_to(data.prior_covariance, (*shape, 6)).copy()

    phase_s = np.zeros((warmup + repetitions, len(PHASES)))

    def step(k: int) -> None:
        nonlocal mean, cov
        _, mean, cov = dekf_step(
            model,
            mean,
            cov,
            data.ranges_m[k],
            data.tracker_position_ned_m[k],
            weights,
            F,
            Q,
            phase_s[k],
        )

    samples = timed(step, warmup, repetitions)
    pairs = n_trackers * n_targets
    return Timing(
        samples_us=samples * 1e6 / pairs,
        pairs=pairs,
        phase_samples_us=phase_s[warmup:] * 1e6 / pairs,
    )


def range_hx(x: FloatArray, tracker_position_ned_m: FloatArray) -> FloatArray:
    """filterpy ``Hx``: predicted range (1, 1) of the (6, 1) state from the tracker (eq. 3)."""
    diff = x[:3, 0] - tracker_position_ned_m
    return np.array([[np.sqrt(diff @ diff)]])


def range_jacobian(x: FloatArray, tracker_position_ned_m: FloatArray) -> FloatArray:
    """filterpy ``HJacobian``: ∂d/∂x (1, 6) of the range (Algorithm 1 line 7)."""
    diff = x[:3, 0] - tracker_position_ned_m
    jac = np.zeros((1, 6))
    jac[0, :3] = diff / np.sqrt(diff @ diff)
    return jac


def make_filterpy_ekf(data: Data) -> Any:
    """A filterpy EKF with the paper's F, Q, R = σ² and ``data``'s prior for target 0."""
    from filterpy.kalman import ExtendedKalmanFilter

    ekf = ExtendedKalmanFilter(dim_x=6, dim_z=1)
    ekf.F = PAPER_MODEL.transition_matrix(DT_S)
    ekf.Q = PAPER_MODEL.process_noise(DT_S, Q_TILDE)
    ekf.R = np.array([[RANGE_SIGMA_M**2]])
    ekf.x = data.prior_mean[0].reshape(6, 1).copy()
    ekf.P = data.prior_covariance[0].copy()
    return ekf


def time_filterpy(data: Data, warmup: int, repetitions: int) -> Timing:
    """Time one filterpy ``predict`` + ``update`` of a single filter on ``data``'s pair (0, 0)."""
    ekf = make_filterpy_ekf(data)

    def step(k: int) -> None:
        position = data.tracker_position_ned_m[k, 0]
        ekf.predict()
        ekf.update(
            data.ranges_m[k, 0, 0],
            range_jacobian,
            range_hx,
            args=(position,),
            hx_args=(position,),
        )

    return Timing(samples_us=timed(step, warmup, repetitions) * 1e6, pairs=1)


def sanity_check(data: Data) -> dict[str, float | bool]:
    """One step from the same prior and range: our posterior/predicted means vs filterpy's."""
    model = PAPER_MODEL
    posterior, predicted, _ = dekf_step(
        model,
        data.prior_mean[None, :1],
        data.prior_covariance[None, :1],
        data.ranges_m[0, :1, :1],
        data.tracker_position_ned_m[0, :1],
        complete_graph_weights(1),
        model.transition_matrix(DT_S),
        model.process_noise(DT_S, Q_TILDE),
    )
    ekf = make_filterpy_ekf(data)
    position = data.tracker_position_ned_m[0, 0]
    ekf.update(
        data.ranges_m[0, 0, 0], range_jacobian, range_hx, args=(position,), hx_args=(position,)
    )
    posterior_ref = np.asarray(ekf.x[:, 0], dtype=np.float64).copy()
    ekf.predict()
    predicted_ref = np.asarray(ekf.x[:, 0], dtype=np.float64)
    posterior_diff = float(np.max(np.abs(posterior[0, 0] - posterior_ref)))
    predicted_diff = float(np.max(np.abs(predicted[0, 0] - predicted_ref)))
    return {
        "posterior_mean_max_abs_diff": posterior_diff,
        "predicted_mean_max_abs_diff": predicted_diff,
        "tolerance": SANITY_TOLERANCE_M,
        "ok": max(posterior_diff, predicted_diff) <= SANITY_TOLERANCE_M,
    }


def machine_info() -> dict[str, Any]:
    """What the figures were measured on."""
    cpu = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "platform": platform.platform(),
    }


def positive_int(text: str) -> int:
    """argparse type: an integer ≥ 1."""
    try:
        value = int(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from exc
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions (CI smoke run)")
    parser.add_argument("--trackers", type=positive_int, default=100, help="batched N")
    parser.add_argument("--targets", type=positive_int, default=100, help="batched M")
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the figures here")
    parser.add_argument("--seed", type=int, default=0, help="random data seed")
    parser.add_argument(
        "--clock",
        choices=("wall", "cpu"),
        default="wall",
        help="time samples by wall time or by this process's CPU time (default: wall)",
    )
    return parser.parse_args(argv)


def _joined(rounds: list[Timing]) -> Timing:
    """The samples of several rounds of one figure as one Timing."""
    phases = [r.phase_samples_us for r in rounds if r.phase_samples_us is not None]
    return Timing(
        samples_us=np.concatenate([r.samples_us for r in rounds]),
        pairs=rounds[0].pairs,
        phase_samples_us=np.concatenate(phases) if len(phases) == len(rounds) else None,
    )


def _line(label: str, timing: Timing) -> str:
    text = (
        f"{label:<44} median {timing.median_us:10.3f} µs   p90 {timing.p90_us:10.3f} µs"
        f"   ({timing.samples_us.size} reps)"
    )
    phases = timing.phase_medians_us()
    if phases is not None:
        text += "\n" + " " * 44 + "  " + ", ".join(f"{k} {v:.3f}" for k, v in phases.items())
    return text


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    CLOCK[0] = time.process_time if args.clock == "cpu" else time.perf_counter
    reps = QUICK if args.quick else FULL
    rng = np.random.default_rng(args.seed)
    n_single = reps.warmup_single + max(reps.single, reps.filterpy)
    single_data = make_data(1, 1, n_single, rng)
    batched_data = make_data(args.trackers, args.targets, reps.warmup_batched + reps.batched, rng)

    try:
        import filterpy  # noqa: F401

        have_filterpy = True
    except ImportError:
        have_filterpy = False

    info = machine_info()
    print(
        f"machine: {info['cpu']}, {info['cores']} cores, Python {info['python']}, "
        f"numpy {info['numpy']}"
    )
    kernels = "compiled (numba)" if compiled.kernels() is not None else "numpy"
    print(f"kernels: {kernels}; BLAS threads: {os.environ['OPENBLAS_NUM_THREADS']}")
    print(
        "DEKF step = correct (range every step) → fuse (Metropolis, complete graph) "
        "→ state_form → predict; 6-state CV, Δt = 0.1 s, σ = 10 m"
    )

    sanity: dict[str, float | bool] | None = None
    if have_filterpy:
        sanity = sanity_check(single_data)
        verdict = "ok" if sanity["ok"] else "FAIL"
        print(
            f"sanity (one step vs filterpy, tol {SANITY_TOLERANCE_M:g} m): posterior mean "
            f"max |Δ| = {sanity['posterior_mean_max_abs_diff']:.3e}, predicted mean "
            f"max |Δ| = {sanity['predicted_mean_max_abs_diff']:.3e} → {verdict}"
        )
    else:
        print("filterpy not installed (pip install 'hullwatch[bench]'): no comparison")

    single = time_dekf(single_data, reps.warmup_single, reps.single)
    # Batched and filterpy in alternating rounds, so a load that comes and goes on a shared
    # machine weighs on both figures alike; each round restarts the filters from the prior.
    batched_rounds: list[Timing] = []
    reference_rounds: list[Timing] = []
    for _ in range(ROUNDS):
        batched_rounds.append(
            time_dekf(batched_data, reps.warmup_batched, max(1, reps.batched // ROUNDS))
        )
        if have_filterpy:
            reference_rounds.append(
                time_filterpy(single_data, reps.warmup_single, max(1, reps.filterpy // ROUNDS))
            )
    batched = _joined(batched_rounds)
    reference = _joined(reference_rounds) if have_filterpy else None

    print()
    print(_line("hullwatch DEKF, single pair (1 × 1)", single))
    print(_line(f"hullwatch DEKF, batched {args.trackers} × {args.targets}, per pair", batched))
    print(f"{'':<44} (one batched step: median {batched.median_us * batched.pairs / 1e3:.2f} ms)")
    ratios: dict[str, float] = {}
    if reference is not None:
        print(_line("filterpy EKF predict + update, single", reference))
        ratios = {
            "single": reference.median_us / single.median_us,
            "batched": reference.median_us / batched.median_us,
        }
        verdict = "PASS" if ratios["batched"] >= AIM_RATIO else "MISS"
        print()
        print(
            f"filterpy / hullwatch per pair: single {ratios['single']:.2f}×, "
            f"batched {ratios['batched']:.1f}×"
        )
        print(f"aim: ≥ {AIM_RATIO:g}× faster per pair when batched → {verdict}")

    if args.json is not None:
        result = {
            "benchmark": "bench_dekf",
            "quick": bool(args.quick),
            "machine": info,
            "kernels": kernels,
            "blas_threads": os.environ["OPENBLAS_NUM_THREADS"],
            "clock": args.clock,
            "config": {
                "target_model": PAPER_MODEL.name,
                "dt_s": DT_S,
                "range_sigma_m": RANGE_SIGMA_M,
                "q_tilde": Q_TILDE,
                "trackers": args.trackers,
                "targets": args.targets,
                "graph": "complete",
                "seed": args.seed,
            },
            "dekf_single_pair": single.as_json(),
            "dekf_batched_per_pair": batched.as_json(),
            "filterpy_ekf": None if reference is None else reference.as_json(),
            "ratio_filterpy_over_ours": ratios or None,
            "aim_ratio_batched": AIM_RATIO,
            "aim_met": None if not ratios else ratios["batched"] >= AIM_RATIO,
            "sanity": sanity,
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
