"""MAVSDK (the native `mavsdk` 4.x binding) flies the fake vehicle through the GcsServer over real UDP:
discovery, telemetry, take-off altitude parameter, arm, take-off, a 3-waypoint mission (Mission plugin, frame
GLOBAL_RELATIVE_ALT), mission download, land, disarm. Nothing in the server knows it is MAVSDK."""
import asyncio
import math
import socket
import time

import numpy as np
import pytest

import mavsdk  # noqa: E402  (a pinned test dependency: pyproject.toml)
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.mission import Mission, MissionItem, MissionPlan  # noqa: E402
from mavsdk.plugins.param import Param  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, LandedState, Telemetry  # noqa: E402

from tests.gcs_fake_vehicle import FakeVehicle, ServerThread  # noqa: E402

NAN = float("nan")


def _quiet(level, message, file, line):
    return level.value < 2  # drop MAVSDK's debug/info chatter, keep warnings and errors


mavsdk.log_subscribe(_quiet)


def _until(pred, timeout=8.0, period=0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(period)
    return False


def _waypoint(home, x, y, alt):
    lat, lon, _ = home.to_global([x, y, -alt])
    return MissionItem(lat, lon, alt, NAN, True, NAN, NAN, MissionItem.CameraAction.NONE, NAN, NAN, NAN, NAN, NAN,
                       MissionItem.VehicleAction.NONE)


def test_mavsdk_flies_a_mission_through_the_server():
    with ServerThread(FakeVehicle(time_scale=3.0)) as st:
        m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            m.add_any_connection(f"udpout://127.0.0.1:{st.port}")
            system = m.first_autopilot(5.0)
            assert system is not None, "MAVSDK did not discover the autopilot"
            tel, act, par, mis = Telemetry(system), Action(system), Param(system), Mission(system)
            home = st.vehicle.home

            assert _until(lambda: tel.health_all_ok()), tel.health()
            pos = tel.position()
            assert pos.latitude_deg == pytest.approx(home.lat_deg, abs=1e-7)
            assert pos.longitude_deg == pytest.approx(home.lon_deg, abs=1e-7)
            assert pos.relative_altitude_m == pytest.approx(0.0, abs=1e-3)
            assert _until(lambda: tel.flight_mode() == FlightMode.POSCTL)
            assert tel.landed_state() == LandedState.ON_GROUND
            # PX4 flavour: MAVSDK's take-off altitude is the MIS_TAKEOFF_ALT parameter (PARAM_SET, float)
            act.set_takeoff_altitude(1.5)
            assert st.server.params.get("MIS_TAKEOFF_ALT") == pytest.approx(1.5)
            assert act.get_takeoff_altitude() == pytest.approx(1.5)
            assert par.get_param_int("PP_ESTIMATOR") == 0  # INT32, bytewise on the wire

            act.arm()
            assert _until(lambda: tel.armed())
            act.takeoff()
            assert _until(lambda: tel.in_air() and tel.flight_mode() == FlightMode.HOLD)
            assert _until(lambda: abs(tel.position().relative_altitude_m - 1.5) < 0.01), tel.position()

            legs = [(0.5, 0.0), (0.5, 0.5), (0.0, 0.5)]
            mis.upload_mission(MissionPlan([_waypoint(home, x, y, 1.5) for x, y in legs]))
            assert [w.seq for w in st.server.mission.waypoints] == [0, 1, 2]
            for wp, (x, y) in zip(st.server.mission.waypoints, legs):
                assert np.allclose(wp.p_w, [x, y, -1.5], atol=0.012)
            back = mis.download_mission().mission_items
            assert [(round(i.latitude_deg * 1e7), round(i.longitude_deg * 1e7)) for i in back] == \
                [(round(h.x), round(h.y)) for h in st.server.mission.items]

            mis.start_mission()
            assert _until(lambda: mis.is_mission_finished(), timeout=10.0), mis.mission_progress()
            assert st.vehicle.mission_reached == 2
            assert np.allclose(st.vehicle.p, [0.0, 0.5, -1.5], atol=0.012)
            progress = mis.mission_progress()
            assert (progress.current, progress.total) == (3, 3)

            act.land()
            assert _until(lambda: not tel.in_air(), timeout=10.0)
            act.disarm()
            assert _until(lambda: not tel.armed())
            assert [c[0] for c in st.vehicle.calls].count("takeoff") == 1
        finally:
            m.destroy()
        assert st.server.handler_errors == 0, st.server.last_error
        assert st.server.ep.bad_packets == 0


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_mavsdk_asyncio_listening_for_the_server_as_fixed_peer():
    """The other wiring: MAVSDK listens (udpin) and the server sends to it as its fixed peer."""
    from mavsdk.asyncio import Mavsdk as AsyncMavsdk
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    port = _free_udp_port()

    async def fly():
        async with AsyncMavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as m:
            await m.add_any_connection(f"udpin://127.0.0.1:{port}")
            with ServerThread(FakeVehicle(), peer=("127.0.0.1", port)) as st:
                system = await m.first_autopilot(timeout_s=5.0)
                assert system is not None
                tel = TelemetryAsync(system)
                async for pos in tel.subscribe_position():
                    assert math.isclose(pos.latitude_deg, st.vehicle.home.lat_deg, abs_tol=1e-7)
                    break
                assert await system.autopilot_type() is not None
                assert st.server.handler_errors == 0, st.server.last_error

    asyncio.run(asyncio.wait_for(fly(), timeout=20.0))
