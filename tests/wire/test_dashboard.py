"""``slamcal dashboard`` without a browser: the fleet model over real Zenoh, the server's checks over real HTTP.

The browser end to end (a daemon, the dashboard, headless Chromium) is
tests/acceptance/test_dashboard_browser.py.
"""

from __future__ import annotations

import asyncio
import http.client
import json
import math
import threading
import time
from contextlib import contextmanager

import aiohttp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from estimator.cli import main as cli_main
from estimator.io import messages as msgs
from estimator.wire import dashboard as dash
from estimator.wire import zenoh_io as zio
from estimator.wire.fleet import Fleet, ellipse, floor_basis, project_pose, split_key
from tests.support.daemon import NO_SCOUTING

Y_UP = [0.0, 1.0, 0.0]


def test_a_key_belongs_to_the_longest_kind_it_ends_with():
    assert split_key("fleet/r1/footprint/pose") == ("fleet/r1", "footprint/pose")
    assert split_key("fleet/r1/pose") == ("fleet/r1", "pose")
    assert split_key("fleet/r1/device/pose") == ("fleet/r1", "device/pose")
    assert split_key("slamcal/status") == ("slamcal", "status")
    assert split_key("status") is None
    assert split_key("fleet/r1/tf") is None


def test_a_y_up_map_is_seen_from_above():
    basis = floor_basis(Y_UP)
    np.testing.assert_allclose(basis, [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(np.cross(basis[0], basis[1]), basis[2], atol=1e-12)  # right-handed, seen from +n
    rng = np.random.default_rng(0)
    for _ in range(5):
        n = rng.normal(size=3)
        b = floor_basis(n)
        np.testing.assert_allclose(b @ b.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(b[2], n / np.linalg.norm(n), atol=1e-12)
    # A footprint 2 m along map x and 3 m along map -z, turned 30 deg about the map's up (y), x forward:
    yaw = math.radians(30.0)
    q = Rotation.from_rotvec([0.0, yaw, 0.0]).as_quat()
    cov = np.diag([4e-4, 1e-4, 9e-4, 1e-6, 2.5e-5, 1e-6])  # x, y, z, rot x, rot y, rot z (map axes)
    view = project_pose([2.0, 0.7, -3.0], q, cov, basis)
    assert view["x"] == pytest.approx(2.0) and view["y"] == pytest.approx(3.0)
    # Turning about +y takes x towards -z, which is +e2: a positive heading in the view.
    assert view["yaw"] == pytest.approx(yaw)
    assert view["height"] == pytest.approx(0.7)
    np.testing.assert_allclose(view["cov"], [[4e-4, 0.0], [0.0, 9e-4]], atol=1e-15)
    assert view["sigma_yaw"] == pytest.approx(5e-3)
    e = ellipse(view["cov"])
    assert e["a"] == pytest.approx(math.sqrt(5.991 * 9e-4)) and e["b"] == pytest.approx(math.sqrt(5.991 * 4e-4))
    assert abs(math.cos(e["angle"])) == pytest.approx(0.0, abs=1e-9)  # the major axis along the view's y


def _status(prefix: str, uptime: float, rejected: dict | None = None, floor=None, **extra) -> bytes:
    return json.dumps({"stamp": time.time(), "uptime_s": uptime, "prefix": prefix, "estimator": "OnlineEstimator",
                       "inputs": {"device/pose": {"received": 3, "accepted": 3, "rejected": 0, "rate_hz": 30.0}},
                       "rejected": rejected or {}, "health": {"state": "ok", "floor": floor}, **extra}).encode()


def _grid_bytes(width: int, height: int, resolution: float, origin: tuple[float, float]) -> bytes:
    T = msgs.TYPESTORE.types
    data = np.full(width * height, -1, dtype=np.int8)
    data[: width] = 100
    msg = T[msgs.OCCUPANCY_GRID](
        header=T["std_msgs/msg/Header"](stamp=msgs.stamp_of(5.0), frame_id="map"),
        info=T["nav_msgs/msg/MapMetaData"](
            map_load_time=msgs.stamp_of(5.0), resolution=resolution, width=width, height=height,
            origin=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=origin[0], y=origin[1], z=0.0),
                orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))),
        data=data)
    return bytes(msgs.TYPESTORE.serialize_cdr(msg, msgs.OCCUPANCY_GRID))


@contextmanager
def listening_fleet(pattern: str):
    """A Fleet fed by a Listener on a loopback peer, and a publishing peer connected to it."""
    ep = f"tcp/127.0.0.1:{zio.free_port()}"
    dz = zio.open_session(NO_SCOUTING, listen=[ep])
    fleet = Fleet()
    listener = dash.Listener(dz, pattern, fleet)
    pz = zio.open_session(NO_SCOUTING, connect=[ep])
    try:
        yield fleet, pz
    finally:
        listener.close()
        zio.close_quietly(pz, dz)


def _wait(predicate, timeout: float = 5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError("timed out")


def test_the_fleet_hears_each_robot_under_the_pattern_and_only_those():
    with listening_fleet("fleet/*") as (fleet, pz):
        pubs = {}

        def put(key, payload, heard=True, **kw):
            """Publish, and (when the dashboard hears it) take it in, as the push loop does every 0.1 s."""
            if key not in pubs:
                pubs[key] = pz.declare_publisher(key)
                if heard:
                    _wait(lambda: pubs[key].matching_status.matching)
            before = fleet.samples
            pubs[key].put(payload, **kw)
            if heard:
                _wait(lambda: fleet.samples > before)
                fleet.process()

        put("fleet/r1/floor", msgs.encode_plane(np.array([0.0, 1.0, 0.0, -0.2])))
        time.sleep(0.2)
        cov = np.diag([1e-4, 4e-4, 9e-4, 1e-6, 1e-6, 1e-6])
        for k in range(3):
            put("fleet/r1/footprint/pose", msgs.encode_pose_with_covariance(
                10.0 + k, "map", np.array([1.0 + k, 0.2, -2.0]), np.array([0, 0, 0, 1.0]), cov))
        timing = {"time_offset_s": 0.05, "time_offset_std_s": 0.001, "source": "online"}
        q0 = np.array([0.0, 0.0, 0.0, 1.0])
        q1 = Rotation.from_rotvec([0.0, 0.0, 0.01]).as_quat()
        put("fleet/r1/calibration", msgs.encode_pose_with_covariance(10.0, "head", np.array([0.1, 0.0, 0.2]), q0,
                                                                      np.eye(6) * 1e-6),
            attachment=json.dumps(timing).encode())
        time.sleep(dash.PUSH_PERIOD + 0.5)  # the next drift point is DRIFT_STEP_S later
        put("fleet/r1/calibration", msgs.encode_pose_with_covariance(12.0, "head", np.array([0.1, 0.003, 0.2]), q1,
                                                                      np.eye(6) * 4e-6))
        put("fleet/r1/status", _status("fleet/r1", 5.0))
        put("fleet/r1/status", _status("fleet/r1", 0.4))  # uptime went back: the daemon restarted
        put("fleet/r1/capture", json.dumps({"next": "turn the base 90 deg in place",
                                            "parameters": {"tz": {"sigma": 0.004, "target": 0.001}}}).encode())
        put("fleet/r1/map", _grid_bytes(40, 30, 0.05, (-1.0, -0.5)))
        put("fleet/r1/status", b"{not json")  # undecodable: counted, nothing else changes
        put("fleet/r1/footprint/pose", b"\x00\x01garbage")
        put("fleet/r2/footprint/pose",
            msgs.encode_pose_with_covariance(3.0, "map", np.array([5.0, 0.0, 1.0]), np.array([0, 0, 0, 1.0]), cov))
        put("elsewhere/r3/status", _status("elsewhere/r3", 1.0), heard=False)  # not under the pattern
        put("fleet/a/b/status", _status("fleet/a/b", 1.0), heard=False)  # two chunks: not fleet/*

        _wait(lambda: fleet.detail("fleet/r1") and fleet.detail("fleet/r1")["dashboard_errors"].get("footprint/pose"))
        _wait(lambda: "fleet/r2" in fleet.robots)
        time.sleep(0.2)
        assert sorted(fleet.robots) == ["fleet/r1", "fleet/r2"]
        d = fleet.detail("fleet/r1")
        # The floor stream's y-up normal: the footprint (1 + k, 0.2, -2) seen from above at (1 + k, 2).
        assert d["floor"]["source"] == "floor stream"
        assert d["pose"]["source"] == "footprint/pose"
        assert (d["pose"]["x"], d["pose"]["y"]) == pytest.approx((3.0, 2.0))
        np.testing.assert_allclose(d["pose"]["cov"], [[1e-4, 0.0], [0.0, 9e-4]], atol=1e-15)
        assert [p[1:3] for p in d["track"]["points"]] == [[1.0, 2.0], [2.0, 2.0], [3.0, 2.0]]
        # Drift: translation change in mount axes and Log(R R0^T), the std of each.
        cal = d["calibration"]
        assert cal["timing"] is None and cal["first"]["translation"] == pytest.approx([0.1, 0.0, 0.2])
        last = d["drift"]["points"][-1]
        assert last[2] == pytest.approx([0.0, 0.003, 0.0, 0.0, 0.0, 0.01], abs=1e-9)
        assert last[3] == pytest.approx([2e-3] * 6)
        assert d["drift"]["points"][0][2] == pytest.approx([0.0] * 6)
        assert fleet.robots["fleet/r1"].calibration_first["timing"] == timing
        assert d["restarts"] == 1 and d["status"]["uptime_s"] == 0.4
        assert d["dashboard_errors"] == {"status": 1, "footprint/pose": 1}
        assert d["capture"]["next"].startswith("turn the base")
        assert d["grid"]["width"] == 40 and d["grid"]["origin"] == pytest.approx([-1.0, -0.5, 0.0])
        grid = fleet.grid_payload("fleet/r1")
        import base64
        cells = np.frombuffer(base64.b64decode(grid["data"]), dtype=np.int8)
        assert cells.size == 1200 and (cells[:40] == 100).all() and (cells[40:] == -1).all()
        # Only the new points after a mark; all of them for another epoch.
        epoch = d["track"]["epoch"]
        again = fleet.detail("fleet/r1", track_after=(epoch, d["track"]["points"][1][0]))
        assert [p[1] for p in again["track"]["points"]] == [3.0] and not again["track"]["reset"]
        assert fleet.detail("fleet/r1", track_after=(epoch + 7, 10**6))["track"]["reset"]
        assert "status" not in fleet.detail("fleet/r1", status_after=d["status_version"])  # the page has it
        summaries = {s["prefix"]: s for s in fleet.summaries()}
        assert summaries["fleet/r1"]["state"] == "ok" and summaries["fleet/r2"]["state"] == "no status"
        json.dumps(fleet.snapshot(), allow_nan=False)  # all of it is plain JSON


def test_the_navigation_pose_takes_over_the_map_view():
    fleet = Fleet()
    cov = np.diag([1e-4, 1e-4, 0, 0, 0, 4e-4])
    fp = msgs.encode_pose_with_covariance(1.0, "map", np.array([9.0, 9.0, 9.0]), np.array([0, 0, 0, 1.0]), cov)
    assert fleet.on_sample("r/footprint/pose", fp, expected_kind="footprint/pose")
    assert not fleet.on_sample("r/footprint/pose", fp, expected_kind="pose")  # the `**/pose` subscriber's copy
    q = Rotation.from_rotvec([0, 0, 0.5]).as_quat()
    fleet.on_sample("r/pose", msgs.encode_pose_with_covariance(1.0, "map", np.array([1.0, 2.0, 0.0]), q, cov))
    d = fleet.detail("r")
    assert d["pose"]["source"] == "pose" and (d["pose"]["x"], d["pose"]["y"], d["pose"]["yaw"]) == pytest.approx(
        (1.0, 2.0, 0.5))
    assert d["pose"]["sigma_yaw"] == pytest.approx(0.02)
    assert d["track"]["source"] == "pose" and len(d["track"]["points"]) == 1
    for k in range(5):  # arrivals are all counted; the latest is decoded
        fleet.on_sample("r/device/pose", msgs.encode_pose_stamped(2.0 + k, "map", np.array([k, 0.0, 0.0]),
                                                                 np.array([0, 0, 0, 1.0])))
    d = fleet.detail("r")
    assert d["streams"]["device/pose"]["heard"] == 5 and d["streams"]["device/pose"]["stamp"] == 6.0
    assert d["device"]["position"] == [4.0, 0.0, 0.0]
    clock = [time.time() + 10.0]
    fleet.clock = lambda: clock[0]
    assert fleet.summaries()[0]["state"] == "offline"  # nothing heard for 10 s


# ---------------------------------------------------------------------- the server


@contextmanager
def served(fleet: Fleet, **options):
    port = zio.free_port()
    opts = dash.DashboardOptions(port=port, **options)
    stop, ready, box = threading.Event(), threading.Event(), {}

    def target():
        try:
            dash.serve(fleet, opts, stop, lambda url: (box.setdefault("url", url), ready.set()))
        except BaseException as exc:  # noqa: BLE001
            box["error"] = exc
            ready.set()

    th = threading.Thread(target=target, daemon=True)
    th.start()
    assert ready.wait(10) and "error" not in box, box
    try:
        yield port
    finally:
        stop.set()
        th.join(10)


def _get(port: int, path: str, headers: dict | None = None, method: str = "GET") -> tuple[int, dict, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    conn.request(method, path, headers=headers or {})
    r = conn.getresponse()
    out = r.status, dict(r.getheaders()), r.read()
    conn.close()
    return out


async def _ws(port: int, headers: dict | None = None,
              want: tuple[str, ...] = ("hello", "fleet", "robot")) -> list[dict]:
    """The first messages a page viewing ``slamcal`` gets, until one of each type in ``want`` came."""
    async with aiohttp.ClientSession() as s:
        async with s.ws_connect(f"http://127.0.0.1:{port}/ws", headers=headers or {}) as ws:
            await ws.send_str(json.dumps({"type": "view", "prefix": "slamcal"}))
            got = []
            while not set(want) <= {m["type"] for m in got}:
                assert len(got) < 20, got
                got.append(json.loads((await ws.receive(timeout=5)).data))
            return got


def test_a_non_loopback_dashboard_refuses_every_request_without_its_token():
    fleet = Fleet()
    fleet.on_sample("slamcal/status", _status("slamcal", 1.0))
    with served(fleet, host="0.0.0.0", token="s3cret") as port:
        for path in ("/", "/static/app.js", "/api/fleet", "/ws", "/no/such/page", "/?token=wrong"):
            status, headers, _ = _get(port, path)
            assert status == 401, path
            assert "Bearer" in headers.get("WWW-Authenticate", "")
        assert _get(port, "/api/fleet", {"Authorization": "Bearer wrong"})[0] == 401
        assert _get(port, "/ws", {"Connection": "Upgrade", "Upgrade": "websocket", "Sec-WebSocket-Version": "13",
                                  "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ=="})[0] == 401
        with pytest.raises(aiohttp.WSServerHandshakeError) as refused:
            asyncio.run(_ws(port))
        assert refused.value.status == 401
        # With it: a header, the query (which sets the page's cookie), or that cookie.
        status, _, body = _get(port, "/api/fleet", {"Authorization": "Bearer s3cret"})
        assert status == 200 and json.loads(body)["robots"][0]["prefix"] == "slamcal"
        status, headers, body = _get(port, "/?token=s3cret")
        assert status == 200 and b"slamcal dashboard" in body
        cookie = headers["Set-Cookie"].split(";")[0]
        assert "HttpOnly" in headers["Set-Cookie"] and "SameSite=Strict" in headers["Set-Cookie"]
        assert _get(port, "/static/app.js", {"Cookie": cookie})[0] == 200
        got = asyncio.run(_ws(port, {"Cookie": cookie}))
        robot = next(m for m in got if m["type"] == "robot")
        assert robot["detail"]["status"]["uptime_s"] == 1.0


def test_a_loopback_dashboard_is_read_only_and_for_its_own_page():
    with served(Fleet()) as port:
        status, headers, body = _get(port, "/")
        assert status == 200 and "connect-src 'self'" in headers["Content-Security-Policy"]
        assert _get(port, "/static/app.js")[0] == 200
        assert _get(port, "/static/../dashboard.py")[0] == 404
        assert _get(port, "/api/fleet", method="POST")[0] == 405  # nothing to change
        assert _get(port, "/", {"Host": "evil.example:80"})[0] == 403  # DNS rebinding
        with pytest.raises(aiohttp.WSServerHandshakeError) as refused:
            asyncio.run(_ws(port, {"Origin": "http://evil.example"}))
        assert refused.value.status == 403
        got = asyncio.run(_ws(port, {"Origin": f"http://127.0.0.1:{port}"}, want=("hello", "fleet")))
        assert next(m for m in got if m["type"] == "fleet")["robots"] == []


def test_the_command_refuses_bad_usage_with_one_line(capsys):
    port = zio.free_port()
    assert cli_main(["dashboard", "--no-multicast", "--http", f"0.0.0.0:{port}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--http 0.0.0.0" in err[0] and "--token" in err[0]
    assert cli_main(["dashboard", "--no-multicast", "--prefix", "/fleet"]) == 2
    assert "--prefix '/fleet'" in capsys.readouterr().err
    assert cli_main(["dashboard", "--no-multicast", "--http", "localhost"]) == 2
    assert "ADDR:PORT" in capsys.readouterr().err
    with __import__("socket").socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        busy = taken.getsockname()[1]
        assert cli_main(["dashboard", "--no-multicast", "--http", f"127.0.0.1:{busy}"]) == 2
    assert "cannot listen" in capsys.readouterr().err


def test_any_prefix_under_a_double_star_pattern():
    with listening_fleet("**") as (fleet, pz):
        pub = pz.declare_publisher("site/a/robot7/footprint/pose")
        _wait(lambda: pub.matching_status.matching)
        pub.put(msgs.encode_pose_with_covariance(1.0, "map", np.array([1.0, 2.0, 0.0]), np.array([0, 0, 0, 1.0]),
                                                 np.eye(6) * 1e-4))
        _wait(lambda: fleet.samples >= 1)
        time.sleep(0.2)  # the `**/pose` subscriber's copy is left to the footprint's
        assert [s["prefix"] for s in fleet.summaries()] == ["site/a/robot7"]
        assert fleet.detail("site/a/robot7")["pose"]["source"] == "footprint/pose"
        zio.close_quietly(pub)
