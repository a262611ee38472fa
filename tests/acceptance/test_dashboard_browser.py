"""The dashboard end to end in a real browser: a daemon replaying a simulated session, the dashboard, headless Chromium.

Everything is checked through the page's DOM (what it shows and the data-*
attributes of what it drew), never its source. One short rover session
(12 s, replayed at 3x); the daemon runs in this process (online estimator)
and restarts once; a second daemon (pass-through) joins the fleet. The tests
share one set-up and run in order.

Set ``SLAMCAL_DASHBOARD_SCREENSHOTS=DIR`` to keep the screenshots in DIR
(the README's come from ``DIR=docs``); otherwise they go to a temp folder.
"""

from __future__ import annotations

import json
import math
import os
import queue
import threading
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
import zenoh

from estimator.core import poses
from estimator.io import messages as msgs
from estimator.io.calibfile import read_calibration
from estimator.io.session import read_session
from estimator.wire import replay as zt
from estimator.wire import zenoh_io as zio
from estimator.wire.run import make_estimator
from tests.support.browser import chromium_page, need_browser, start_dashboard, stop_process
from tests.support.daemon import NO_SCOUTING, running_daemon, sim_config

R1, R2 = "fleet/r1", "fleet/r2"
STATUS_PERIOD = 0.2  # s: the daemons' status period here


def _hash(prefix: str) -> str:
    return "#/robot/" + prefix.replace("/", "%2F")


class Daemon:
    """A daemon in a thread of this process that can be stopped and started again (same port, same state file)."""

    def __init__(self, config: Any, tmp: Path, prefix: str, kind: str, calibration: Any, **where: Any) -> None:
        self.config, self.tmp, self.prefix, self.kind, self.calibration, self.where = \
            config, tmp, prefix, kind, calibration, where
        self._stack: ExitStack | None = None

    def start(self) -> None:
        self._stack = ExitStack()
        estimator = make_estimator(self.kind, self.config, self.calibration)
        self._stack.enter_context(running_daemon(self.config, self.tmp, prefix=self.prefix, estimator=estimator,
                                                 state_file=self.tmp / f"{self.prefix.replace('/', '_')}.state.yaml",
                                                 **self.where))

    def stop(self) -> None:
        if self._stack is not None:
            self._stack.close()
            self._stack = None


@dataclass
class Stack:
    folder: Path
    config: Any
    shots: Path
    page: Any
    zs: zenoh.Session
    r1: Daemon
    r2: Daemon
    dash_ep: str
    samples: Any  # the session's, as slamcal reads it
    footprints: dict[tuple[str, float], np.ndarray] = field(default_factory=dict)  # (prefix, stamp) -> T
    statuses: queue.SimpleQueue = field(default_factory=queue.SimpleQueue)  # (perf_counter, R1's status)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def marker(self) -> dict[str, str]:
        return self.page.evaluate("() => ({...document.getElementById('marker').dataset})")

    def shown_stamp(self) -> float | None:
        stamp = self.marker().get("stamp")
        return float(stamp) if stamp else None


@pytest.fixture(scope="module")
def stack(simulated, tmp_path_factory):
    need_browser()
    tmp = tmp_path_factory.mktemp("dashboard")
    shots = Path(os.environ.get("SLAMCAL_DASHBOARD_SCREENSHOTS") or tmp)
    shots.mkdir(parents=True, exist_ok=True)
    folder = simulated("rover", "rover", 0, duration=12.0)
    config = sim_config(folder, status_period=STATUS_PERIOD)
    calibration = read_calibration(folder / "truth" / "extrinsic.yaml")
    r1_ep, dash_ep, http_port = (f"tcp/127.0.0.1:{zio.free_port()}", f"tcp/127.0.0.1:{zio.free_port()}",
                                 zio.free_port())
    with ExitStack() as stack_:
        proc = start_dashboard(http_port, "--prefix", "fleet/*", "--listen", dash_ep, "--connect", r1_ep, cwd=tmp)
        stack_.callback(lambda: _stopped_cleanly(proc))
        r1 = Daemon(config, tmp, R1, "online", calibration, listen=[r1_ep])
        r1.start()
        stack_.callback(r1.stop)
        r2 = Daemon(config, tmp, R2, "pass-through", calibration, connect=[dash_ep])
        stack_.callback(r2.stop)
        # The test's peer talks to the daemon and to the dashboard (peers do not relay for each other).
        zs = zio.open_session(NO_SCOUTING, connect=[r1_ep, dash_ep])
        stack_.callback(zio.close_quietly, zs)
        page = stack_.enter_context(chromium_page(1400, 1000))
        s = Stack(folder, config, shots, page, zs, r1, r2, dash_ep, read_session(folder / "session", config))

        def on_footprint(sample: zenoh.Sample) -> None:
            v = msgs.pose_from_msg(msgs.deserialize(sample.payload.to_bytes(), msgs.POSE_WITH_COVARIANCE))
            with s.lock:
                s.footprints[(str(sample.key_expr).rsplit("/footprint/pose", 1)[0], v.stamp)] = \
                    poses.from_tq(v.translation, v.quat_xyzw)

        subs = [zs.declare_subscriber("fleet/*/footprint/pose", on_footprint),
                zs.declare_subscriber(f"{R1}/status", lambda smp: s.statuses.put(
                    (time.perf_counter(), json.loads(smp.payload.to_bytes()))))]
        stack_.callback(zio.close_quietly, *subs)
        page.goto(f"http://127.0.0.1:{http_port}/{_hash(R1)}")
        page.wait_for_selector("#connection[data-state='open']", timeout=10_000)
        yield s
        assert not s.page.errors, s.page.errors


def _stopped_cleanly(proc) -> None:
    status, out, err = stop_process(proc)
    assert status == 0, (out, err)


def _floor_normal(folder: Path) -> np.ndarray:
    coef = yaml.safe_load((folder / "truth" / "scenario.yaml").read_text())["floor_coef"]
    n = np.asarray(coef[:3], dtype=float)
    return n / np.linalg.norm(n)


# The marker's attributes and the canvas pixel under it, read in one go (no redraw in between).
READ_MARKER = """() => {
  const m = {...document.getElementById('marker').dataset};
  if (!m.px) return null;
  const c = document.getElementById('map'), r = window.devicePixelRatio || 1;
  const x = Math.round(Number(m.px) * r), y = Math.round(Number(m.py) * r);
  m.rgba = Array.from(c.getContext('2d').getImageData(x, y, 1, 1).data);
  return m;
}"""


def _check_marker(s: Stack, prefix: str = R1) -> float:
    """The drawn footprint against the published one of the same stamp; the error in pixels."""
    m = s.page.evaluate(READ_MARKER)
    stamp = float(m["stamp"])
    with s.lock:
        T = s.footprints[(prefix, stamp)]
    assert m["source"] == "footprint/pose"
    e1, e2 = np.array(json.loads(m["e1"])), np.array(json.loads(m["e2"]))
    n = _floor_normal(s.folder)  # the view is from above the session's floor (the device's map is y-up)
    assert abs(e1 @ n) < 0.01 and abs(e2 @ n) < 0.01 and np.cross(e1, e2) @ n > 0.999
    x_pub, y_pub = T[:3, 3] @ e1, T[:3, 3] @ e2
    view = json.loads(m["view"])
    scale = float(view["scale"])  # px per metre
    x_drawn = view["mx"] + (float(m["px"]) - view["W"] / 2) / scale
    y_drawn = view["my"] - (float(m["py"]) - view["H"] / 2) / scale
    error_px = math.hypot(x_drawn - x_pub, y_drawn - y_pub) * scale
    assert error_px < 1.0, (error_px, m)
    assert m["rgba"][:3] == [214, 39, 40], m  # ... and the marker is really drawn there, in its red
    return error_px


def test_the_robot_is_drawn_where_the_daemon_says_it_is(stack):
    s = stack
    result: dict = {}
    replaying = threading.Thread(target=lambda: result.setdefault("r", zt.replay(
        s.folder / "session", zio.Keys(R1), 3.0, s.zs, topics=s.config.topics, wait_subscribers=5.0)))
    replaying.start()
    errors, seen = [], set()
    while replaying.is_alive():  # while the robot drives: every shown position against the published one
        stamp = s.shown_stamp()
        if stamp is not None and stamp not in seen:
            seen.add(stamp)
            errors.append(_check_marker(s))
        time.sleep(0.25)
    replaying.join()
    published = result["r"].counts[zio.DEVICE_POSE]
    last = float(s.samples.stamps[-1])
    s.page.wait_for_function(f"() => Number(document.getElementById('marker').dataset.stamp) >= {last - 1e-6}",
                             timeout=10_000)
    errors.append(_check_marker(s))
    assert len(errors) >= 5, errors
    print(f"\n{len(errors)} shown positions, {published} published; error max {max(errors):.3f} px "
          f"(scale {float(s.marker()['scale']):.1f} px/m)")
    # The page shows the trajectory and the rest of the robot's state.
    assert s.page.locator("#robot-state").inner_text() == "ok"
    s.page.wait_for_function(
        f"() => document.querySelectorAll(\"#inputs tr[data-key='device/pose'] td\")[2]?.textContent === '{published}'",
        timeout=5_000)  # the status' received count
    legend = s.page.locator("#map-legend").inner_text()
    # The trajectory: the footprint as taken in every 0.1 s (4 s of replay), kept where it moved.
    assert int(legend.split("trajectory (")[1].split(" points")[0]) > 20
    assert s.page.locator("#calibration tr[data-param='tz']").count() == 1


def test_a_rejected_message_shows_within_a_second(stack):
    s = stack
    while not s.statuses.empty():
        s.statuses.get()
    pub = s.zs.declare_publisher(f"{R1}/device/pose", encoding=zio.cdr_encoding(msgs.POSE_STAMPED))
    try:
        stamp = float(s.samples.stamps[-1]) + 0.01
        pub.put(msgs.encode_pose_stamped(stamp, "map", np.array([math.nan, 0.0, 0.0]), np.array([0.0, 0.0, 0.0, 1.0])))
        deadline = time.monotonic() + 5.0
        while True:  # the first status with the rejection, as it arrives on Zenoh
            arrived, status = s.statuses.get(timeout=max(0.01, deadline - time.monotonic()))
            if status.get("rejected", {}).get(zio.DEVICE_POSE, {}).get("nan"):
                break
        s.page.wait_for_function(
            """() => { const row = "#rejections tr[data-key='device/pose'][data-reason='nan'] .count";
                       const c = document.querySelector(row); return c && c.textContent === '1'; }""",
            timeout=5_000, polling=10)
        shown = time.perf_counter()
    finally:
        zio.close_quietly(pub)
    delay = shown - arrived
    print(f"\nrejection on the page {1e3 * delay:.0f} ms after its status arrived on Zenoh")
    assert delay < 1.0
    assert s.page.locator("#inputs tr[data-key='device/pose'] [data-field='rejected']").inner_text() == "1"
    s.page.screenshot(path=str(s.shots / "dashboard_robot.png"), full_page=True)


def test_a_second_robot_joining_appears_in_the_overview(stack):
    s = stack
    s.page.goto(s.page.url.split("#")[0] + "#/")
    s.page.wait_for_selector(f"tr.robot-row[data-prefix='{R1}']", timeout=5_000)
    assert s.page.locator("tr.robot-row").count() == 1
    s.r2.start()
    s.page.wait_for_selector(f"tr.robot-row[data-prefix='{R2}']", timeout=10_000)
    assert s.page.locator("tr.robot-row").count() == 2
    assert s.page.locator(f"tr.robot-row[data-prefix='{R1}']").get_attribute("data-state") == "ok"
    s.page.wait_for_selector(f"tr.robot-row[data-prefix='{R2}'][data-state='waiting']", timeout=5_000)  # its status
    s.page.screenshot(path=str(s.shots / "dashboard_fleet.png"), full_page=True)
    s.page.locator(f"tr.robot-row[data-prefix='{R2}'] td").nth(1).click()  # a click opens it
    s.page.wait_for_selector(f"#robot-view[data-prefix='{R2}']:not([hidden])", timeout=5_000)
    s.page.wait_for_function("() => document.getElementById('robot-state').textContent === 'waiting'", timeout=5_000)
    assert s.page.locator("#fleet-view").is_hidden()


def _grid_bytes(width: int, height: int, resolution: float, origin: tuple[float, float]) -> bytes:
    """An OccupancyGrid in map: free inside, a wall round the edge, a 0.5 m pillar at (1.5, 1.5)."""
    T = msgs.TYPESTORE.types
    cells = np.zeros((height, width), dtype=np.int8)
    cells[0, :] = cells[-1, :] = cells[:, 0] = cells[:, -1] = 100
    i0, j0 = int((1.5 - origin[1]) / resolution), int((1.5 - origin[0]) / resolution)
    cells[i0 - 5:i0 + 5, j0 - 5:j0 + 5] = 100
    cells[:5, :5] = -1
    pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=origin[0], y=origin[1], z=0.0),
                                       orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
    msg = T[msgs.OCCUPANCY_GRID](
        header=T["std_msgs/msg/Header"](stamp=msgs.stamp_of(1.0), frame_id="map"),
        info=T["nav_msgs/msg/MapMetaData"](map_load_time=msgs.stamp_of(1.0), resolution=resolution, width=width,
                                           height=height, origin=pose),
        data=cells.reshape(-1))
    return bytes(msgs.TYPESTORE.serialize_cdr(msg, msgs.OCCUPANCY_GRID))


def test_the_navigation_pose_is_drawn_on_its_map_and_the_capture_guides(stack):
    # What a daemon with a map and a capture adds: <prefix>/pose, <prefix>/map, <prefix>/capture (published here).
    s, R3 = stack, "fleet/r3"
    pubs = {k: s.zs.declare_publisher(f"{R3}/{k}") for k in ("pose", "map", "capture", "status")}
    try:
        deadline = time.monotonic() + 10.0
        while not all(p.matching_status.matching for p in pubs.values()):
            assert time.monotonic() < deadline, "the dashboard never subscribed"
            time.sleep(0.05)
        pubs["map"].put(_grid_bytes(80, 60, 0.05, (-1.0, -0.5)))
        capture = {"next": "pitch the head up to +0.3 rad and back",
                   "parameters": {"tx": {"sigma": 0.0008, "target": 0.001}, "tz": {"sigma": 0.004, "target": 0.001}}}
        s.page.goto(s.page.url.split("#")[0] + _hash(R3))
        yaw = 0.6
        q = [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]
        for k in range(12):
            x, y = 0.2 + 0.1 * k, 0.4 + 0.05 * k
            pubs["pose"].put(msgs.encode_pose_with_covariance(50.0 + 0.1 * k, "map", np.array([x, y, 0.0]), np.array(q),
                                                              np.diag([4e-4, 1e-4, 0.0, 0.0, 0.0, 1e-3])))
            pubs["capture"].put(json.dumps(capture).encode())
            pubs["status"].put(json.dumps({"uptime_s": 1.0 + k, "prefix": R3, "health": {"state": "ok"},
                                           "tracking": {"state": "ok"}}).encode())
            time.sleep(0.1)
        s.page.wait_for_function("() => Number(document.getElementById('marker').dataset.stamp) >= 51.1 - 1e-6",
                                 timeout=5_000)
    finally:
        zio.close_quietly(*pubs.values())
    m = s.page.evaluate(READ_MARKER)
    assert m["source"] == "pose"
    view = json.loads(m["view"])
    scale = float(view["scale"])
    x_drawn = view["mx"] + (float(m["px"]) - view["W"] / 2) / scale
    y_drawn = view["my"] - (float(m["py"]) - view["H"] / 2) / scale
    assert math.hypot(x_drawn - 1.3, y_drawn - 0.95) * scale < 1.0
    assert m["rgba"][:3] == [214, 39, 40]
    # The pillar's cells are drawn black, in the same view.
    px, py = view["W"] / 2 + (1.5 - view["mx"]) * scale, view["H"] / 2 - (1.5 - view["my"]) * scale
    rgba = s.page.evaluate("""([x, y]) => Array.from(document.getElementById('map').getContext('2d')
                                .getImageData(Math.round(x), Math.round(y), 1, 1).data)""", [px, py])
    assert rgba[:3] == [0, 0, 0], rgba
    assert "occupancy grid" in s.page.locator("#map-legend").inner_text()
    assert s.page.locator("#capture-card").is_visible()
    assert s.page.locator("#capture-next").inner_text().startswith("pitch the head up")
    assert s.page.get_attribute("#capture-bars .bar[data-param='tx']", "data-progress") == "1.000"
    assert s.page.get_attribute("#capture-bars .bar[data-param='tz']", "data-progress") == "0.250"
    assert "ok" in s.page.locator("[data-field='tracking']").inner_text()
    s.page.screenshot(path=str(s.shots / "dashboard_navigation.png"), full_page=True)


def test_the_page_keeps_working_when_the_daemon_restarts(stack):
    s = stack
    s.page.goto(s.page.url.split("#")[0] + _hash(R1))
    s.page.wait_for_function("() => document.getElementById('robot-state').textContent === 'ok'", timeout=5_000)
    uptime_before = float(s.page.get_attribute("#robot-view", "data-uptime"))
    s.r1.stop()
    s.page.wait_for_function("() => document.getElementById('robot-state').textContent === 'offline'", timeout=10_000)
    s.r1.start()  # same port, same state file
    s.page.wait_for_function("() => document.getElementById('robot-view').dataset.restarts === '1'", timeout=15_000)
    assert float(s.page.get_attribute("#robot-view", "data-uptime")) < uptime_before
    # New device poses after the restart, answered and drawn: the same page, never reloaded.
    samples = s.samples
    t, q = poses.to_tq(samples.map_T_device[-1])
    names = list(samples.joint_names)
    pubs = {k: s.zs.declare_publisher(f"{R1}/{k}", encoding=zio.cdr_encoding(zio.KEY_TYPES[k]))
            for k in (zio.DEVICE_POSE, zio.JOINT_STATES)}
    try:
        deadline = time.monotonic() + 10.0
        while not all(p.matching_status.matching for p in pubs.values()):
            assert time.monotonic() < deadline, "the restarted daemon never subscribed"
            time.sleep(0.05)
        stamp = float(samples.stamps[-1])
        for _ in range(10):
            stamp += 0.05
            pubs[zio.JOINT_STATES].put(msgs.encode_joint_state(stamp, names, samples.joint_positions[-1]))
            pubs[zio.DEVICE_POSE].put(msgs.encode_pose_stamped(stamp, samples.map_frame, t, q))
            time.sleep(0.03)
    finally:
        zio.close_quietly(*pubs.values())
    s.page.wait_for_function(f"() => Number(document.getElementById('marker').dataset.stamp) >= {stamp - 1e-6}",
                             timeout=10_000)
    _check_marker(s)
    assert s.page.get_attribute("#connection", "data-state") == "open"
    assert s.page.locator("#robot-state").inner_text() != "offline"
