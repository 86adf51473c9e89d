"""The monitor's map outputs, once a second: ADSB_VEHICLE traffic on ``--out`` links and the
``--plot`` top view (a PNG, and a window when a display exists).

The monitor's loop calls :meth:`MapOutputs.update` after each refresh; what is sent and drawn
is computed by the pure :mod:`gcs.traffic` and :mod:`gcs.top_view`.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from estimator.core import cli_values
from estimator.core.frames import DEFAULT_ORIGIN, GeodeticOrigin
from estimator.wire import TruthMessage
from gcs import top_view, traffic
from gcs.mavlink_client import MavlinkClient

__all__ = ["MapOutputs", "map_options"]

_PERIOD_S = 1.0


def map_options(p: argparse.ArgumentParser) -> None:
    """The monitor's ``--traffic``, ``--origin`` and ``--plot`` options."""
    g = p.add_argument_group("map outputs")
    g.add_argument(
        "--traffic",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="send every vessel's truth and every companion's estimate as ADSB_VEHICLE on the "
        "--out links once a second, for QGroundControl's and MAVProxy's maps (default: on)",
    )
    g.add_argument(
        "--origin",
        type=cli_values.origin,
        default=None,
        metavar="LAT,LON,ALT",
        help="fleet origin for the traffic's positions (decimal degrees, m AMSL; default: "
        f"{DEFAULT_ORIGIN.lat_deg:g},{DEFAULT_ORIGIN.lon_deg:g},{DEFAULT_ORIGIN.alt_m:g}, the "
        "default scenario's)",
    )
    g.add_argument(
        "--plot",
        type=Path,
        default=None,
        metavar="FILE.png",
        help="keep a top view (vessels, estimates with 2σ ellipses, circles, UAVs, slots) in "
        "FILE.png, redrawn once a second; also a window when a display exists (default: none)",
    )


def _display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


class _Window:
    """A matplotlib window showing the latest top view (only with a display)."""

    def __init__(self) -> None:
        import matplotlib.pyplot as plt  # an interactive backend, only when there is a display

        self._plt = plt
        plt.ion()
        self._fig = plt.figure("Hullwatch top view")

    def show(self, png: Path) -> None:
        image = self._plt.imread(png)
        self._fig.clf()
        ax = self._fig.add_axes((0.0, 0.0, 1.0, 1.0))
        ax.imshow(image)
        ax.set_axis_off()
        self._plt.pause(0.001)


class MapOutputs:
    """Traffic and top view of a running monitor."""

    def __init__(
        self, *, origin: GeodeticOrigin | None, traffic_on: bool, plot: Path | None, prog: str
    ) -> None:
        self.origin = origin or DEFAULT_ORIGIN
        self.traffic_on = traffic_on
        self.plot = plot
        self.prog = prog
        self.sent = 0
        self.drawn = 0
        self._next_s = -1.0
        self._window: _Window | None = None
        self._window_failed = False
        self._plot_failed = False

    def update(
        self,
        now_s: float,
        client: MavlinkClient,
        statuses: Mapping[int, Mapping[str, Any]],
        truth: TruthMessage | None,
    ) -> None:
        """Send and draw if a second has passed since the last time (``now_s`` monotonic)."""
        if now_s < self._next_s:
            return
        self._next_s = now_s + _PERIOD_S
        if self.traffic_on:
            reports = traffic.estimate_reports(statuses, self.origin)
            if truth is not None:
                heard = [v.sysid for v in client.views()] + list(statuses)
                reports = [
                    *traffic.truth_reports(
                        truth.target_ids.tolist(),
                        truth.target_position_ned_m,
                        truth.target_velocity_ned_mps,
                        self.origin,
                        source_sysid=min(heard, default=1),
                    ),
                    *reports,
                ]
            self.sent += client.send_traffic(reports)
        if self.plot is not None and not self._plot_failed:
            self._draw(statuses, truth)

    def _draw(self, statuses: Mapping[int, Mapping[str, Any]], truth: TruthMessage | None) -> None:
        assert self.plot is not None
        vessels = uavs = None
        if truth is not None:
            ids, sysids = truth.target_ids.tolist(), truth.vehicle_sysids.tolist()
            vessels = dict(zip(ids, truth.target_position_ned_m.tolist(), strict=True))
            uavs = dict(zip(sysids, truth.vehicle_position_ned_m.tolist(), strict=True))
        view = top_view.scene(
            statuses,
            truth_t_s=None if truth is None else truth.t_s,
            truth_vessels=vessels,
            truth_uavs=uavs,
        )
        try:
            top_view.write_png(view, self.plot)
        except (OSError, ImportError) as exc:
            print(f"{self.prog}: warning: --plot {self.plot}: {exc}; no more top views",
                  file=sys.stderr)  # fmt: skip
            self._plot_failed = True
            return
        self.drawn += 1
        if _display() and not self._window_failed:
            try:
                if self._window is None:
                    self._window = _Window()
                self._window.show(self.plot)
            except Exception as exc:  # any GUI backend failure: keep the file, drop the window
                print(f"{self.prog}: warning: no top-view window ({exc}); {self.plot} only",
                      file=sys.stderr)  # fmt: skip
                self._window_failed = True
