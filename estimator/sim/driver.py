"""A simulated robot that does what ``slamcal capture`` asks, over Zenoh.

The driver listens to ``<prefix>/capture`` and, each time a guidance has
seen the end of its last motion (``data_until``), executes the guidance's
``next`` motion (a joint sweep, a base turn or drive, or standing still) on
a ``sim.scenarios.Timeline``, then stands still ``SETTLE`` s. Meanwhile it
publishes, at ``rate`` times real time, what a robot and its strapped
device would: ``<prefix>/device/pose`` (the true ``map_T_device`` with body
noise, in a y-up map), ``<prefix>/joint_states`` (the chain and the wheels,
with encoder noise), ``<prefix>/odom`` (with noise) and, with ``floor``,
``<prefix>/floor`` once a second. Stamps are seconds of simulated time from
``start``. The truth (X and the motions done) is in ``Driver.X`` and
``Driver.motions``.

Run it beside ``slamcal capture`` as ``python -m estimator.sim.driver``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import threading
import time
from typing import Any

import numpy as np
import zenoh
from scipy.spatial.transform import Rotation

from estimator.config import Config
from estimator.core import poses
from estimator.io import messages as msgs
from estimator.sim.robots import load_robot
from estimator.sim.sampling import perturb, planar, random_unit, transform
from estimator.sim.scenarios import Timeline
from estimator.wire import zenoh_io as zio
from estimator.wire.common import add_common_arguments, keys_from_args, open_from_args

log = logging.getLogger(__name__)

SETTLE = 0.5  # s standing still after each motion
STEP = 0.1  # s of simulated time published per step
DONE = ("done", "undetermined", "stopped")


class Driver:
    """The simulated robot (see the module docstring).

    Args:
        robot: a shipped robot's name or a slamcal config's path.
        zsession: an open Zenoh session.
        keys: the prefix.
        seed: the true X, the map frame and the noise follow from it.
        rate: simulated seconds per wall second.
        floor: publish /floor.
        start: the first stamp [s].
        device_rate, joint_rate, odom_rate: the streams' rates [Hz].
    """

    def __init__(self, robot: str, zsession: zenoh.Session, keys: zio.Keys, seed: int = 0, rate: float = 1.0,
                 floor: bool = True, start: float = 100.0, device_rate: float = 30.0, joint_rate: float = 100.0,
                 odom_rate: float = 50.0) -> None:
        self.rob = load_robot(robot)
        self.zsession = zsession
        self.keys = keys
        self.rate = rate
        self.floor = floor
        self.start = start
        self.rates = (device_rate, joint_rate, odom_rate)
        self.rng = np.random.default_rng(seed)
        guess = self.rob.config.extrinsic_guess
        nominal = poses.from_tq(np.array(guess.translation), np.array(guess.rotation_xyzw)) if guess else np.eye(4)
        self.X = nominal @ transform(random_unit(self.rng) * math.radians(self.rng.uniform(2.0, 5.0)), np.zeros(3))
        self.X[:3, 3] += random_unit(self.rng) * self.rng.uniform(0.01, 0.02)
        self.map_T_odom = np.eye(4)
        self.map_T_odom[:3, :3] = (Rotation.from_rotvec([-math.pi / 2, 0, 0])
                                   * Rotation.from_rotvec([0, 0, self.rng.uniform(-math.pi, math.pi)])).as_matrix()
        self.map_T_odom[:3, 3] = self.rng.uniform(-3.0, 3.0, 3)
        chain = list(self.rob.model.chain_joints)
        self.timeline = Timeline({n: self.rob.standing[n] for n in chain}, self.rob.limits)
        self.motions: list[dict[str, Any]] = []
        self.motion_seconds = 0.0
        self._latest: dict[str, Any] | None = None
        self._lock = threading.Lock()
        self._published = 0.0  # simulated seconds published so far
        self._next_floor = 0.0
        self._sent = [-1, -1, -1]  # per stream (device, joints, odometry): the last sample index published
        self._last_end = 1.0  # s: the end of the last motion (and its settling); guidance must have seen it
        self._subscriber: Any = None
        self.final: dict[str, Any] | None = None

    # ------------------------------------------------------------------ the truth
    def _joints_at(self, t: np.ndarray) -> np.ndarray:
        tl, rob = self.timeline, self.rob
        _, _, yaw, path = tl.base(t)
        cols = [tl.head[n].at(t) for n in rob.model.chain_joints]
        for w in rob.wheels:
            cols.append(w.sign * (path - yaw * w.lateral) / w.radius)
        return np.stack(cols, axis=1) if cols else np.zeros((len(t), 0))

    def _map_T_device(self, t: np.ndarray) -> np.ndarray:
        rob = self.rob
        footprint_T_mount = rob.model.footprint_T_mount_batch(tuple(rob.reported), self._joints_at(t))
        x, y, yaw, _ = self.timeline.base(t)
        return self.map_T_odom @ planar(x, y, yaw) @ footprint_T_mount @ self.X

    # ------------------------------------------------------------------ publishing
    def _publish_until(self, t_end: float) -> None:
        """Publish every stream's samples in (published, t_end], paced at ``rate``."""
        while self._published < t_end - 1e-9:
            t1 = min(self._published + STEP, t_end)
            batches = []
            for k, r in enumerate(self.rates):
                n1 = math.floor(t1 * r + 1e-6)
                batches.append(np.arange(self._sent[k] + 1, n1 + 1) / r)
                self._sent[k] = max(self._sent[k], n1)
            dev_t, joint_t, odom_t = batches
            if len(dev_t):
                T = perturb(self._map_T_device(dev_t), self.rng, 5e-4, 1e-3)
                tr, q = poses.to_tq(T)
                for i, t in enumerate(dev_t):
                    self._put(zio.DEVICE_POSE, msgs.POSE_STAMPED,
                              msgs.encode_pose_stamped(self.start + t, "map", tr[i], q[i]))
            if len(joint_t):
                values = self._joints_at(joint_t) + self.rng.normal(0, 5e-4, (len(joint_t), len(self.rob.reported)))
                for i, t in enumerate(joint_t):
                    self._put(zio.JOINT_STATES, msgs.JOINT_STATE,
                              msgs.encode_joint_state(self.start + t, self.rob.reported, values[i]))
            if len(odom_t):
                x, y, yaw, _ = self.timeline.base(odom_t)
                odom_T = planar(x + self.rng.normal(0, 1e-3, len(x)), y + self.rng.normal(0, 1e-3, len(x)),
                           yaw + self.rng.normal(0, 1e-3, len(x)))
                tr, q = poses.to_tq(odom_T)
                for i, t in enumerate(odom_t):
                    self._put(zio.ODOM, msgs.ODOMETRY, msgs.encode_odometry(
                        self.start + t, "odom", self.rob.model.footprint_frame, tr[i], q[i]))
            if self.floor and t1 >= self._next_floor:
                normal = self.map_T_odom[:3, 2]
                tilt = self.rng.normal(0, 1e-3, 3)
                tilt -= (tilt @ normal) * normal
                n = Rotation.from_rotvec(tilt).apply(normal)
                d = -normal @ self.map_T_odom[:3, 3] + self.rng.normal(0, 1e-3)
                self._put(zio.FLOOR, msgs.PLANE, msgs.encode_plane(np.array([*n, d])))
                self._next_floor += 1.0
            self._published = t1
            wait = self._wall0 + self._published / self.rate - time.monotonic()
            if wait > 0:
                time.sleep(wait)

    def _put(self, relative: str, msgtype: str, payload: bytes) -> None:
        self.zsession.put(self.keys.key(relative), payload, encoding=zio.cdr_encoding(msgtype))

    # ------------------------------------------------------------------ following the capture
    def _on_capture(self, sample: zenoh.Sample) -> None:
        try:
            g = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self._lock:
            if self._latest is None or g.get("update", 0) >= self._latest.get("update", 0):
                self._latest = g

    def _execute(self, nxt: dict[str, Any]) -> None:
        tl = self.timeline
        t0 = tl.t
        kind = nxt["kind"]
        if kind == "joint":
            tl.sweep(nxt["motion"], list(nxt["targets"]), nxt["speed"], nxt.get("fig4", "mixed"), 0.0)
        elif kind == "turn":
            tl.turn(nxt["targets"][0], nxt["speed"])
        elif kind == "drive":
            tl.drive(nxt["targets"][0], nxt["speed"])
        else:
            tl.still(float(nxt.get("duration_s", 1.0)))
        if kind != "still":
            self.motion_seconds += tl.t - t0
        self.motions.append({"motion": nxt["motion"], "kind": kind, "t0": self.start + t0, "t1": self.start + tl.t})
        tl.still(SETTLE)
        self._last_end = tl.t

    def run(self, stop: threading.Event | None = None, max_seconds: float = 400.0) -> dict[str, Any] | None:
        """Follow the capture until it is done (or ``stop``, or ``max_seconds`` of simulated time)."""
        stop = stop or threading.Event()
        self._subscriber = self.zsession.declare_subscriber(self.keys.key("capture"), self._on_capture)
        self._wall0 = time.monotonic()
        done_at: float | None = None
        try:
            self.timeline.still(1.0)
            while not stop.is_set() and self.timeline.t < max_seconds:
                with self._lock:
                    g = self._latest
                if g is not None and g.get("state") in DONE:
                    self.final = g
                    done_at = done_at if done_at is not None else self.timeline.t
                    if self.timeline.t - done_at > 1.0:
                        break
                    self.timeline.still(STEP)
                elif g is not None and g.get("next") and g["data_until"] >= self.start + self._last_end - 1e-6:
                    self._execute(g["next"])
                else:
                    self.timeline.still(STEP)
                self._publish_until(self.timeline.t)
        finally:
            zio.close_quietly(self._subscriber)
        return self.final


def main(argv: list[str] | None = None) -> int:
    """``python -m estimator.sim.driver --robot pepper [--prefix P] [--connect EP]...``."""
    parser = argparse.ArgumentParser(prog="python -m estimator.sim.driver", description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="pepper", help="a shipped robot or a slamcal config path")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rate", type=float, default=1.0, help="simulated seconds per wall second")
    parser.add_argument("--no-floor", action="store_true", help="publish no /floor")
    add_common_arguments(parser)
    args = parser.parse_args(argv)
    config = Config.from_yaml(args.config) if args.config else Config()
    keys = keys_from_args(args, config)
    zsession = open_from_args(args, config)
    try:
        driver = Driver(args.robot, zsession, keys, args.seed, args.rate, not args.no_floor)
        final = driver.run()
    finally:
        zio.close_quietly(zsession)
    print(json.dumps({"final_state": (final or {}).get("state"), "motion_seconds": driver.motion_seconds,
                      "motions": driver.motions, "X": poses.to_tq_dict(driver.X)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
