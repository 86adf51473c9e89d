"""MAVProxy as a real ground station against hullwatch-sim's GCS port.

MAVProxy runs in a subprocess (``mavproxy_kit``). The test asserts that MAVProxy sees all N
vehicles, names their modes, loads the parameters within 20 s, switches vehicle 2 to GUIDED and
arms it.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "integration"))
from sim_testkit import companion_client, running_sim

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mavproxy_kit import MAVPROXY_MISSING, MavProxy, mavproxy_available

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(90)]

pytest.importorskip("pymavlink")
if not mavproxy_available():
    pytest.skip(MAVPROXY_MISSING, allow_module_level=True)


def test_mavproxy_sees_vehicles_loads_params_and_arms_vehicle_2(tmp_path: Path) -> None:
    n = 3
    with running_sim(vehicles=n, speedup=1.0, extra=["--vehicle-model", "multirotor"]) as sim:
        started = time.monotonic()
        mp = MavProxy(sim.gcs_target, tmp_path)
        try:
            for sysid in range(1, n + 1):
                mp.expect(f"Detected vehicle {sysid}:1", wall_s=15)
            mp.expect("Mode STABILIZE", wall_s=10)
            loaded = mp.expect("Received 27 parameters", wall_s=20)
            assert loaded - started <= 20.0
            mp.send("vehicle 2")
            mp.expect("Set vehicle 2", wall_s=5)
            mp.send("mode GUIDED")
            mp.expect("DO_SET_MODE: ACCEPTED", wall_s=10)
            mp.expect("Mode GUIDED", wall_s=10)
            mp.send("arm throttle")
            mp.expect("COMPONENT_ARM_DISARM: ACCEPTED", wall_s=10)
            mp.expect("ARMED", wall_s=10)
            # Cross-check on vehicle 2's own companion link: GUIDED and armed; vehicle 1 not.
            c2, c1 = companion_client(sim, 1), companion_client(sim, 0)
            try:
                hb = c2.wait_type("HEARTBEAT", sysid=2, wall_s=5)
                assert hb.custom_mode == 4 and hb.base_mode & 128
                hb1 = c1.wait_type("HEARTBEAT", sysid=1, wall_s=5)
                assert hb1.custom_mode == 0 and not hb1.base_mode & 128
            finally:
                c1.close()
                c2.close()
            assert not any("fence breach" in line for line in mp.seen)
        finally:
            mp.close()
