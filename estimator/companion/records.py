"""The per-step record line of ``companion-<sysid>.jsonl`` (design §6).

Mixin of :class:`estimator.runtime.Companion` (see :mod:`estimator.companion.state`).
"""

from __future__ import annotations

from typing import Any

from estimator.companion.state import CompanionState, _Pending
from estimator.core.reference_path import rank_among_live
from estimator.core.tracker import StepDiagnostics, TrackerState
from estimator.core.types import FloatArray
from estimator.wire import DekfMessage, GammaMessage


class Records(CompanionState):
    """One JSON line per step: what went in, what was fused, what came out."""

    def _write_record(
        self,
        p: _Pending,
        state_k: TrackerState,
        diag: StepDiagnostics,
        u: FloatArray,
        setpoint: dict[str, Any],
        dekf: dict[int, DekfMessage],
        present: list[int],
        gammas: dict[int, GammaMessage],
        g_peers: list[int],
        slot: float,
        position_law: FloatArray,
        law_rotation: FloatArray,
        latency_s: float | None,
        processing_s: float | None,
    ) -> None:
        if self._record is None:
            return
        rows, cols = self._triu
        own = p.own
        fused = [
            _fused_entry(
                self.sysid,
                p.k,
                len(p.neighbours),
                self.target_ids,
                own.information_vector,
                own.information_matrix[:, rows, cols],
            )
        ]
        for s in present:
            m = dekf[s]
            fused.append(_fused_entry(s, m.k, m.degree, m.target_ids, m.information_vector,
                                      m.information_matrix[:, rows, cols]))  # fmt: skip
        record = {
            "t_s": p.t_s,
            "k": p.k,
            "sysid": self.sysid,
            "position_ned_m": p.position_ned_m,
            "attitude_rad": p.attitude_rad,
            # What the law was given (eqs. 15–16): the position with the height offset, and the
            # attitude (measured for `rates`, the virtual one for `velocity`), so that a replay
            # recomputes γ and u for either profile.
            "law_position_ned_m": position_law,
            "law_rotation": law_rotation,
            "gamma_rad": float(state_k.gamma_rad),
            "gamma_rate_rad_s": float(state_k.gamma_rate_rad_s),
            "slot_rad": slot,
            "radius_m": float(diag.radius_m),
            "centre_ned_m": diag.centre_ned_m,
            "reference_point_ned_m": diag.reference_point_ned_m,
            "u": u,
            "setpoint": setpoint,
            "engagement": self.engagement,
            "mode": self._mode,  # the autopilot's custom mode when the setpoint went out
            "estimates": [
                {
                    "id": tid,
                    "position_ned_m": position,
                    "velocity_ned_mps": velocity,
                    "sigma_position_m": sigma,
                }
                for tid, position, velocity, sigma in zip(
                    self.target_ids.tolist(),
                    diag.estimate_position_ned_m.tolist(),
                    diag.estimate_velocity_ned_mps.tolist(),
                    diag.sigma_position_m.tolist(),
                    strict=True,
                )
            ],
            "ranges": p.ranges,
            "fused": fused,
            "peer_gamma": [
                {
                    "sysid": s,
                    "k": gammas[s].k,
                    "gamma_rad": gammas[s].gamma_rad,
                    "gamma_rate_rad_s": gammas[s].gamma_rate_rad_s,
                }
                for s in g_peers
            ],
            "rank": rank_among_live(self.sysid, p.members),
            "live": list(p.live),
            "members": list(p.members),
            "neighbours": list(p.neighbours),
            "min_separation_m": self._min_separation_m,
            "dropped": self.dropped(),
            # Input read → setpoint sent [s] (None without a setpoint), and the part of it that
            # was this companion's own processing (not waiting for peers): benchmarks/ reads them.
            "latency_s": latency_s,
            "processing_s": processing_s,
        }
        self._record.write(record)


def _fused_entry(
    sysid: int, k: int, degree: int, ids: Any, vectors: FloatArray, uppers: FloatArray
) -> dict[str, Any]:
    """One fused message of a record (design §6): Ω̃ as its upper triangle, row-major."""
    return {
        "sysid": sysid,
        "k": k,
        "degree": degree,
        "targets": [
            {"id": tid, "information_vector": z, "information_matrix_upper": w}
            for tid, z, w in zip(ids.tolist(), vectors.tolist(), uppers.tolist(), strict=True)
        ],
    }
