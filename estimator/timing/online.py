"""Clock offset and joint latency in the daemon: slowly varying estimates.

Offline, ``estimator.timing.offline`` finds both once per session (calib.yaml's
``time_offset`` and ``joint_latency``). A robot's clock drifts against the
device's (crystals differ by tens of ppm; NTP slews and steps), and a joint
state's latency changes with load; so the online estimator keeps both as a
Kalman filter over ``x = [time_offset, clock skew, joint_latency]``:

- prior: calib.yaml's values and stds. A value not measured from the motion
  (or no calib.yaml: the config's ``time.offset`` / ``time.joint_latency``)
  is a guess: the offset is taken as synchronised to ``time.max_std`` but
  searched for first, without a guess (``search.estimate_time_offset``,
  +-``time.max_offset``) on the first window that turns; the latency gets a
  std of ``time.max_joint_latency / 3``. When only the joints turn, only
  ``offset - latency`` is seen: it goes to the latency unless that would
  pass ``time.max_joint_latency``, then to the offset (as ``calibrate`` does);
- process: the offset moves at a clock skew [s/s] (a third state: prior std
  200 ppm, itself a slow walk) and both wander by ``time.offset_walk`` /
  ``time.latency_walk`` [s/sqrt(s)] of device time;
- measurements: every ``time.online_interval`` seconds of device time (on the
  solver thread, never on the answer path), ``search.refine_timing``
  refines the stream shifts over the last ``time.online_window`` seconds of
  rotations, starting from the current estimate: the device's map_R_device
  (device clock), the odometry's odom_R_footprint and the joints'
  footprint_R_mount(q) (robot clock; forward kinematics at refinement time).
  What the window shows decides what is measured: base and joints both turn,
  both shifts (odometry ``offset``, joints ``offset - latency``); only the
  joints, their shift; only the base, the offset; neither, nothing.
  A measurement is used when its std is below ``time.max_std``; it is fused
  by a Kalman update, unless it lies beyond a chi-square gate of the
  prediction (an outlier: counted, left out). Three gated measurements in a
  row that agree with each other are a step of the clock (NTP, a restarted
  driver): the estimate restarts from them, and the step is counted and logged.

A relocalization or clock reset empties the buffers of that stream (the
window starts over). ``state()`` / ``restore()`` carry the estimate across a
restart (its covariance grown by the walk over the time down).

Thread use: ``add_*`` on the daemon's worker thread, ``update`` on the
solver thread; buffers are swapped under a lock, the shifts read by the
answer path are one tuple assigned at once.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from estimator.config import TimeConfig
from estimator.core.kinematics import RobotModel
from estimator.core.poses import max_angle_from_first
from estimator.errors import ConfigError
from estimator.timing import search

log = logging.getLogger(__name__)

GATE = {1: 10.83, 2: 13.82}  # chi-square 99.9 % for 1 and 2 dof
STEP_RUN = 3  # gated measurements in a row that agree: a step
SKEW_STD = 2e-4  # s/s: the prior std of the clock skew (crystals: tens of ppm)
SKEW_WALK = 1e-7  # s/s per sqrt(s): how fast the skew itself may change
MIN_ROTATION = 0.1  # rad: a stream turns less than this over the window: it tells nothing
REFINE_ITERATIONS = 4  # Gauss-Newton steps from the current estimate (it starts near the answer)
MAX_DEVICE_SAMPLES = 300  # device poses per refinement (10 Hz over the 30 s window)
MIN_STD = 1e-4  # s: a refined std is never taken for better than this (correlated tracker errors)


@dataclass(frozen=True)
class Shifts:
    """What the answer path adds to robot stamps to put them on the device clock [s].

    ``odom`` and ``joints`` hold at device time ``t0``; both move at ``skew`` [s/s] (a robot clock
    that runs fast or slow), so at device time t a robot stamp is device time ``u + shift(t)``.
    """

    odom: float  # = time_offset
    joints: float  # = time_offset - joint_latency
    skew: float = 0.0
    t0: float = 0.0

    def odom_at(self, t: float) -> float:
        """The odometry (and /mount/pose) shift [s] at device time ``t`` [s]."""
        return self.odom + self.skew * (t - self.t0)

    def joints_at(self, t: float) -> float:
        """The joint-state shift [s] at device time ``t`` [s]."""
        return self.joints + self.skew * (t - self.t0)


@dataclass
class Measurement:
    """One refinement: z = H x + noise (R), over a window ending at ``stamp`` (device clock)."""

    stamp: float
    z: np.ndarray
    H: np.ndarray
    R: np.ndarray
    median_residual: float
    what: str  # "both", "joints" or "odom"


class OnlineTiming:
    """The clock offset and joint latency as a random walk, refined from windows of recent rotations.

    Args:
        time: the config's ``time`` section.
        robot: the kinematics (the footprint-mount chain turns the joints into rotations).
        offset, latency: starting values [s].
        offset_std, latency_std: their stds [s]; None: not measured (see the module docstring).
        source: where the starting values came from ("calibration", "config", "state").
    """

    def __init__(self, time: TimeConfig, robot: RobotModel, offset: float, latency: float,
                 offset_std: float | None, latency_std: float | None, source: str) -> None:
        for key in ("online_window", "online_interval"):
            if not getattr(time, key) > 0:
                raise ConfigError(f"time.{key}: must be > 0 s, got {getattr(time, key)}")
        for key in ("offset_walk", "latency_walk", "max_std"):
            if not getattr(time, key) >= 0:
                raise ConfigError(f"time.{key}: must be >= 0, got {getattr(time, key)}")
        self.config = time
        self.enabled = bool(time.online)
        self.robot = robot
        self.chain = tuple(robot.chain_joints)
        self._standing = {n: float(v) for n, v in zip(self.chain, robot.chain_positions({}))}
        # x = [offset, skew, latency]: the offset changes at ``skew`` [s/s], itself a slow walk.
        self.x = np.array([float(offset), 0.0, float(latency)])
        self.P = np.diag([_var(offset_std, time.max_std), SKEW_STD**2, _var(latency_std, time.max_joint_latency / 3.0)])
        self._search = offset_std is None  # a coarse search first: the offset is a guess
        self.source = source
        self.window = float(time.online_window)
        self.interval = float(time.online_interval)
        self.Q = np.diag([time.offset_walk**2, SKEW_WALK**2, time.latency_walk**2])  # per second
        self.shifts = Shifts(float(self.x[0]), float(self.x[0] - self.x[2]))
        self._lock = threading.Lock()
        self._device: collections.deque[tuple[float, np.ndarray]] = collections.deque()
        self._joints: collections.deque[tuple[float, np.ndarray]] = collections.deque()
        self._odom: collections.deque[tuple[float, np.ndarray]] = collections.deque()
        self._stamp: float | None = None  # device time of the estimate
        self._next: float | None = None  # device time of the next refinement
        self._rejected_run: list[Measurement] = []
        self._fk: tuple[np.ndarray, np.ndarray] = (np.zeros(0), np.zeros((0, 4)))  # solver thread only
        self._fk_stale = False
        # Counters (health).
        self.updates = 0
        self.refinements = 0
        self.outliers = 0
        self.steps = 0
        self.searches = 0
        self.no_motion = 0
        self.last: Measurement | None = None

    # ------------------------------------------------------------------ inputs (worker thread)

    def add_device(self, stamp: float, map_R_device: np.ndarray) -> None:
        """A device orientation (3, 3) at a device stamp."""
        if not self.enabled or not np.isfinite(map_R_device).all():
            return
        R = np.array(map_R_device, dtype=float)  # a copy; turned into quaternions at refinement, in a batch
        with self._lock:
            self._device.append((float(stamp), R))
            self._trim(self._device, stamp)

    def add_joints(self, raw_stamp: float, positions: dict[str, float]) -> None:
        """The joints (all held values, by name) at a robot-clock stamp."""
        if not self.enabled or not self.chain:
            return
        v = tuple(float(positions.get(n, self._standing[n])) for n in self.chain)
        if not all(math.isfinite(x) for x in v):
            return
        with self._lock:
            self._joints.append((float(raw_stamp), v))
            self._trim(self._joints, raw_stamp)

    def add_odom(self, raw_stamp: float, odom_R_footprint: np.ndarray) -> None:
        """An odometry orientation (3, 3) at a robot-clock stamp."""
        if not self.enabled or not np.isfinite(odom_R_footprint).all():
            return
        R = np.array(odom_R_footprint, dtype=float)
        with self._lock:
            self._odom.append((float(raw_stamp), R))
            self._trim(self._odom, raw_stamp)

    def restart(self, stream: str, clock_reset: bool = True) -> None:
        """Empty one stream's buffer ("device", "joints" or "odom"): a relocalization or a clock reset.

        A robot clock that reset may have any offset now: the next window is searched without a guess.
        A device clock that reset starts the estimate's own time over (``clock_reset``).
        """
        if stream == "device" and clock_reset:
            # The estimate's time starts over; until then the shifts hold still (no skew term).
            self._stamp = self._next = None
            self.shifts = dataclasses.replace(self.shifts, skew=0.0)
        with self._lock:
            {"device": self._device, "joints": self._joints, "odom": self._odom}[stream].clear()
            if stream == "joints":
                self._fk_stale = True
        if stream != "device":
            self._search = True

    def _trim(self, buf: collections.deque, stamp: float) -> None:
        # A clock step back empties the buffer (the stream starts afresh).
        if len(buf) > 1 and buf[-2][0] >= stamp:
            last = buf.pop()
            buf.clear()
            buf.append(last)
        limit = stamp - self.window - 1.0
        while buf and buf[0][0] < limit:
            buf.popleft()

    # ------------------------------------------------------------------ refinement (solver thread)

    def due(self) -> bool:
        """True when a refinement is due (``time.online_interval`` of device time since the last)."""
        if not self.enabled:
            return False
        with self._lock:
            if not self._device:
                return False
            now = self._device[-1][0]
        if self._next is None:
            self._next = now + self.interval
            if self._stamp is None:
                self._stamp = now
            return False
        return now >= self._next

    def update(self) -> bool:
        """Predict to the newest device stamp, refine over the window and fuse; True when the shifts changed."""
        with self._lock:
            if not self._device:
                return False
            device = list(self._device)
            joints = list(self._joints)
            odom = list(self._odom)
        now = device[-1][0]
        self._next = now + self.interval
        self.refinements += 1
        before = self.shifts
        self._predict(now)
        m = self.measure(device, joints, odom)
        if m is not None:
            self._fuse(m)
        after = self.shifts
        return ((before.odom_at(now), before.joints_at(now), before.skew)
                != (after.odom_at(now), after.joints_at(now), after.skew))

    def _predict(self, now: float) -> None:
        if self._stamp is not None and now > self._stamp:
            dt = now - self._stamp
            F = np.eye(3)
            F[0, 1] = dt
            self.x = F @ self.x
            self.P = F @ self.P @ F.T + self.Q * dt
        self._stamp = now if self._stamp is None else max(self._stamp, now)
        self._set_shifts()

    def _set_shifts(self) -> None:
        t0 = 0.0 if self._stamp is None else self._stamp
        self.shifts = Shifts(float(self.x[0]), float(self.x[0] - self.x[2]), float(self.x[1]), t0)

    def measure(self, device: list, joints: list, odom: list) -> Measurement | None:
        """One refinement of the shifts over buffered samples, or None when the window cannot tell."""
        now = device[-1][0]
        d_st = np.array([s for s, _ in device])
        keep = d_st >= now - self.window
        d_st = d_st[keep]
        d_q = Rotation.from_matrix(np.array([R for (_, R), k in zip(device, keep) if k])).as_quat()
        if len(d_st) < 20 or max_angle_from_first(d_q) < MIN_ROTATION:
            self.no_motion += 1
            return None
        if len(d_st) > MAX_DEVICE_SAMPLES:  # thinned evenly: the cost stays bounded at any pose rate
            step = math.ceil(len(d_st) / MAX_DEVICE_SAMPLES)
            d_st, d_q = d_st[::-1][::step][::-1], d_q[::-1][::step][::-1]
        mid = float(np.mean(d_st)) - now  # the window tells the shifts at its middle (the skew moves them)
        s_odom, s_joint = self.shifts.odom, self.shifts.joints
        tracks, shifts, which = [], [], []
        o_track = self._odom_track(odom, now - s_odom)
        j_track = self._joint_track(joints, now - s_joint)
        o_turns = o_track is not None and max_angle_from_first(o_track[1]) >= MIN_ROTATION
        j_turns = j_track is not None and max_angle_from_first(j_track[1]) >= MIN_ROTATION
        if o_track is not None:
            tracks.append(o_track)
            shifts.append(s_odom)
            which.append("odom")
        if j_track is not None:
            tracks.append(j_track)
            shifts.append(s_joint)
            which.append("joints")
        if not tracks or not (o_turns or j_turns):
            self.no_motion += 1
            return None
        if self._search:
            return self._coarse(d_st, d_q, o_track if o_turns else j_track, "odom" if o_turns else "joints")
        try:
            if o_turns and j_turns:
                est, cov, median = search.refine_timing(d_st, d_q, tracks, shifts, separate=True,
                                                        iterations=REFINE_ITERATIONS)
                z, H, what = np.asarray(est, dtype=float), np.stack([_row("odom", mid), _row("joints", mid)]), "both"
            else:
                # One stream turns: the other, (nearly) still, is left out; its constant rotation
                # cancels in the relative rotations or joins X's (fitted per block).
                what = "odom" if o_turns else "joints"
                k = which.index(what)
                est, cov, median = search.refine_timing(d_st, d_q, [tracks[k]], [shifts[k]],
                                                        iterations=REFINE_ITERATIONS)
                z = np.asarray(est, dtype=float)
                H = _row(what, mid)[None]
        except (ValueError, np.linalg.LinAlgError, FloatingPointError) as exc:
            log.debug("online timing: refinement failed: %s", exc)
            return None
        if cov is None or not np.all(np.isfinite(cov)) or not np.all(np.isfinite(z)):
            self.no_motion += 1
            return None
        R = 0.5 * (np.asarray(cov, dtype=float) + np.asarray(cov, dtype=float).T)
        R = R + np.eye(len(R)) * MIN_STD**2
        if np.max(np.sqrt(np.diag(R))) > self.config.max_std:
            self.no_motion += 1
            return None
        return Measurement(now, z, H, R, float(median), what)

    def _coarse(self, d_st: np.ndarray, d_q: np.ndarray, track: tuple[np.ndarray, np.ndarray] | None,
                what: str) -> Measurement | None:
        """The offset searched without a guess over the window (one turning stream); None: not found."""
        assert track is not None
        shift = self.shifts.odom if what == "odom" else self.shifts.joints
        cfg = dataclasses.replace(self.config, offset=shift)
        est = search.estimate_time_offset(d_st, d_q, track[0], track[1], cfg)
        self.searches += 1
        if not est.accepted or est.std is None:
            log.info("online timing: no offset found in the window (%s)", est.reason)
            return None
        var = max(float(est.std), MIN_STD) ** 2
        H = _row(what, 0.0)[None]
        m = Measurement(float(d_st[-1]), np.array([est.time_offset]), H, np.array([[var]]), est.rotation_residual,
                        what)
        self._search = False
        before = self.x.copy()
        self._set_from(m, m.z)
        log.info("online timing: searched the %s stream: shift %.4f s (offset %.4f -> %.4f s, latency %.4f -> %.4f s)",
                 what, est.time_offset, before[0], self.x[0], before[2], self.x[2])
        self.last = m
        return None  # applied here, not fused again

    def _recent(self, buf: list, robot_now: float) -> tuple[np.ndarray, list] | None:
        """The stamps and values of a robot stream over the window (robot clock), or None: too few."""
        st = np.array([s for s, _ in buf])
        keep = st >= robot_now - self.window - 1.0
        if keep.sum() < 10:
            return None
        return st[keep], [v for (_, v), k in zip(buf, keep) if k]

    def _odom_track(self, odom: list, robot_now: float) -> tuple[np.ndarray, np.ndarray] | None:
        recent = self._recent(odom, robot_now)
        if recent is None:
            return None
        return recent[0], Rotation.from_matrix(np.array(recent[1])).as_quat()

    def _joint_track(self, joints: list, robot_now: float) -> tuple[np.ndarray, np.ndarray] | None:
        recent = self._recent(joints, robot_now)
        if recent is None:
            return None
        st, sel = recent
        # Forward kinematics once per joint state: the windows overlap, the last one's results are kept
        # (dropped when the joint stream restarted: the same stamps may hold other joints then).
        if self._fk_stale:
            self._fk, self._fk_stale = (np.zeros(0), np.zeros((0, 4))), False
        c_st, c_q = self._fk
        reuse = np.zeros(len(st), dtype=bool)
        q = np.empty((len(st), 4))
        if len(c_st):
            idx = np.clip(np.searchsorted(c_st, st), 0, len(c_st) - 1)
            reuse = c_st[idx] == st
            q[reuse] = c_q[idx[reuse]]
        new = np.flatnonzero(~reuse)
        if len(new):
            T = self.robot.footprint_T_mount_batch(self.chain, np.array([sel[i] for i in new]))
            q[new] = Rotation.from_matrix(T[:, :3, :3]).as_quat()
        self._fk = (st, q)
        return st, q

    def _fuse(self, m: Measurement) -> bool:
        self.last = m
        v = m.z - m.H @ self.x
        S = m.H @ self.P @ m.H.T + m.R
        d2 = float(v @ np.linalg.solve(S, v))
        if d2 > GATE[len(v)]:
            self.outliers += 1
            self._rejected_run.append(m)
            if self._is_step():
                self._restart_from(self._rejected_run)
                return True
            log.info("online timing: a %s refinement %.1f sigma from the estimate left out (%s)",
                     m.what, math.sqrt(d2), ", ".join(f"{1e3 * a:.1f} ms" for a in v))
            return False
        self._rejected_run = []
        K = self.P @ m.H.T @ np.linalg.inv(S)
        self.x = self.x + K @ v
        I_KH = np.eye(3) - K @ m.H
        self.P = I_KH @ self.P @ I_KH.T + K @ m.R @ K.T  # Joseph form: stays symmetric, positive
        self.updates += 1
        if self.source != "online":
            self.source = "online"
        self._set_shifts()
        return True

    def _is_step(self) -> bool:
        run = self._rejected_run[-STEP_RUN:]
        if len(run) < STEP_RUN or len({m.what for m in run}) != 1:
            return False
        z = np.array([m.z for m in run])
        mean = z.mean(axis=0)
        for m in run:
            d = m.z - mean
            if float(d @ np.linalg.solve(m.R, d)) > GATE[len(d)]:
                return False
        return True

    def _restart_from(self, run: list[Measurement]) -> None:
        m = run[-1]
        z = np.mean([r.z for r in run[-STEP_RUN:]], axis=0)
        before = self.x.copy()
        self._set_from(m, z)
        self.steps += 1
        self._rejected_run = []
        log.warning("online timing: the %s clock stepped: offset %.4f -> %.4f s, latency %.4f -> %.4f s",
                    m.what, before[0], self.x[0], before[2], self.x[2])

    def _set_from(self, m: Measurement, z: np.ndarray) -> None:
        """Restart the measured combination from ``z`` (covariance ``m.R``); the unmeasured one keeps its value."""
        # The skew restarts too (a step is no drift); z is taken for the present (a window's worth old).
        x, P = self.x.copy(), self.P.copy()
        x[1] = 0.0
        P[1, :] = P[:, 1] = 0.0
        P[1, 1] = SKEW_STD**2
        if m.what == "both":
            x[0], x[2] = z[0], z[0] - z[1]
            Hi = np.array([[1.0, 0.0], [1.0, -1.0]])  # (offset, latency) from (odom shift, joint shift)
            C = Hi @ m.R @ Hi.T
            P[np.ix_([0, 2], [0, 2])] = C
            P[0, 1] = P[1, 0] = P[2, 1] = P[1, 2] = 0.0
        elif m.what == "odom":
            x[0] = z[0]
            P[0, :] = P[:, 0] = 0.0
            P[0, 0] = m.R[0, 0]
        else:  # joints: offset - latency = z; the latency takes it, unless beyond max_joint_latency
            latency = x[0] - z[0]
            if abs(latency) <= self.config.max_joint_latency:
                x[2] = latency
                P[2, :] = P[:, 2] = 0.0
                P[2, 2] = m.R[0, 0] + P[0, 0]
            else:  # a clock offset: the latency keeps its value
                x[0] = z[0] + x[2]
                P[0, :] = P[:, 0] = 0.0
                P[0, 0] = m.R[0, 0] + P[2, 2]
        self.x, self.P = x, 0.5 * (P + P.T)
        self.source = "online"
        self._set_shifts()

    # ------------------------------------------------------------------ outputs

    @property
    def offset(self) -> float:
        """The clock offset, device minus robot clock [s]."""
        return float(self.x[0])

    @property
    def latency(self) -> float:
        """The joint latency [s]."""
        return float(self.x[2])

    @property
    def skew(self) -> float:
        """The clock skew: the offset's rate of change [s/s]."""
        return float(self.x[1])

    def stds(self) -> tuple[float, float]:
        """Of the offset and the latency [s]."""
        return float(math.sqrt(max(self.P[0, 0], 0.0))), float(math.sqrt(max(self.P[2, 2], 0.0)))

    def summary(self) -> dict[str, Any]:
        """The estimate for status and for /calibration's attachment (seconds)."""
        so, sl = self.stds()
        h = np.array([1.0, 0.0, -1.0])
        last = self.last
        return {
            "time_offset_s": self.offset,
            "time_offset_std_s": so,
            "joint_latency_s": self.latency,
            "joint_latency_std_s": sl,
            "clock_skew_ppm": 1e6 * self.skew,  # the offset's rate of change, parts per million
            "joint_shift_s": self.shifts.joints,  # offset - latency: what a joint stamp gets added
            "joint_shift_std_s": float(math.sqrt(max(float(h @ self.P @ h), 0.0))),
            "source": self.source,
            "online": self.enabled,
            "updates": self.updates,
            "refinements": self.refinements,
            "outliers": self.outliers,
            "steps": self.steps,
            "searches": self.searches,
            "no_motion": self.no_motion,
            "last_measured": None if last is None else last.what,
            "last_residual_rad": None if last is None else last.median_residual,
        }

    def state(self) -> dict[str, Any]:
        """The estimate as plain data for the daemon's state file (``restore`` reads it)."""
        return {"x": [float(v) for v in self.x], "P": [[float(v) for v in row] for row in self.P],
                "stamp": self._stamp, "source": self.source}

    def restore(self, state: dict[str, Any]) -> None:
        """Resume from ``state()`` (the covariance grows by the walk from its stamp on). Raises ValueError."""
        x = np.asarray(state["x"], dtype=float).reshape(3)
        P = np.asarray(state["P"], dtype=float).reshape(3, 3)
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(P))) or np.min(np.linalg.eigvalsh(P)) <= 0:
            raise ValueError("timing state not finite or not positive definite")
        stamp = state.get("stamp")
        self._stamp = None if stamp is None else float(stamp)
        self._next = None
        self.x, self.P = x, P
        self.source = f"state ({state.get('source', '?')})"
        self._set_shifts()


def _row(what: str, dt: float) -> np.ndarray:
    """The measurement row of a stream's shift, ``dt`` [s] from the estimate's time (x = offset, skew, latency)."""
    return np.array([1.0, dt, 0.0]) if what == "odom" else np.array([1.0, dt, -1.0])


def _var(std: float | None, default: float) -> float:
    s = default if std is None or not math.isfinite(std) or std <= 0 else float(std)
    return max(s, MIN_STD) ** 2


__all__ = ["OnlineTiming", "Shifts", "Measurement"]
