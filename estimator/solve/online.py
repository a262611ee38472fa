"""The daemon's estimator: X with drift, a fixed-lag smoother, an answer for every device pose.

``OnlineEstimator`` implements ``estimator.core.interface.Estimator``. Two paths:

- the answer path (``on_device_pose``): kinematics at the device stamp, the
  latest estimate of X, the per-frame floor alignment about the mount origin
  (the paper's R_a) and the footprint covariance, through
  ``graph.footprint_one``: the batch ``graph.correct_footprints`` /
  ``graph.footprint_covariances`` for one pose, in plain small-matrix math,
  with what depends only on the estimate (X^-1, X's covariance in mount axes)
  computed once per estimate and what depends only on the floor once per
  plane. It never waits for a solve.
- the solve path (``solve``): the keyframes chosen on the answer path (one
  every ``daemon.keyframe_interval`` s) go into an
  ``IncrementalFixedLagSmoother`` (iSAM2) keeping ``daemon.lag`` seconds of
  keyframes, with the factors of ``estimator.solve.graph``. The new estimate
  replaces the old one in one assignment, so the answer path always sees a
  consistent (X, covariance) pair.

By default the solve runs on a thread of the estimator's own
(``background=True``), woken per keyframe; with ``background=False`` the
caller runs ``solve()`` (``run_online`` does, after each pose, so it is
deterministic). An iSAM2 update holds the GIL only while it runs on one
keyframe's factors, which bounds what it adds to an answer's latency.

Bounded cost: the window holds ``lag / keyframe_interval`` keyframes. iSAM2
leaves an empty slot in its factor list for each factor marginalisation
removes (borglab/gtsam #1452); with ``findUnusedFactorSlots`` (the fixed-lag
smoother's own default, which a bare ``ISAM2Params`` lacks) new factors fill
those slots, so the list stays at the window's size and no periodic rebuild
(a batch elimination of the whole window, the solver's slowest update) is
needed. Should empty slots still pile up (more than ``MAX_EMPTY_SLOTS`` and
more than the live factors), the smoother is rebuilt from its own factors
(relinearised at the current estimate): a check of two counts at every
keyframe.

Failures: a GTSAM ``RuntimeError`` (indeterminate system), a non-finite or
runaway estimate never leaves ``solve``: the smoother is rebuilt from the last
good estimate and covariance as a prior, the failure is counted
(``health()["solver_failures"]``) and the keyframe that caused it is dropped.

State (``state()`` / ``restore()``): X, its covariance, the drift from the
calibration it started from, the time; a restart resumes from there (the
covariance grown by the drift rate over the time it was down). A calib.yaml
given at start wins over a saved state that started from another calibration.

One job, one module: the estimator's inputs, both paths, its failure
handling, health and state share one object's locks and caches, and
``run_online`` is its in-process driver; the graph pieces it shares with
smoothing live in ``estimator.solve.graph``.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np

from estimator.config import Config
from estimator.core import poses
from estimator.core.calibration import Calibration, covariance_in_mount_axes
from estimator.core.events import Event
from estimator.core.interface import (
    CalibrationEstimate,
    DevicePose,
    FloorSample,
    FootprintEstimate,
    JointSample,
    OdomSample,
)
from estimator.core.kinematics import RobotModel
from estimator.core.samples import Samples
from estimator.errors import SessionError
from estimator.solve import graph as g
from estimator.solve.passthrough import PassThroughEstimator
from estimator.timing.online import OnlineTiming, Shifts

log = logging.getLogger(__name__)

STATE_FORMAT = 1
MAX_EMPTY_SLOTS = 256  # empty factor slots (beyond the live factors' count) that trigger an exact rebuild
MAX_STEP_ROTATION = 0.3  # rad: a larger jump of X in one keyframe is a runaway solve
MAX_STEP_TRANSLATION = 0.2  # m
CHANGED_ROTATION = 1e-3  # rad: X moved this much since the last /calibration: publish now
CHANGED_TRANSLATION = 1e-3  # m
MAX_DOWNTIME = 3600.0  # s: drift growth after a restart is capped at this much time
TIMING_WINDOW = 2000  # solve times kept for health


@dataclass(frozen=True)
class _Estimate:
    """The latest solved X: what the answer path reads (never mutated, only replaced)."""

    stamp: float  # the keyframe stamp it holds for [s]
    X: np.ndarray  # (4, 4) mount_T_device
    X_inv: np.ndarray  # (4, 4)
    covariance: np.ndarray  # (6, 6) GTSAM tangent [rot; trans]
    mount_cov: np.ndarray  # (6, 6) g.mount_covariance: X's and the device's noise in mount axes (answer path)

    @classmethod
    def of(cls, stamp: float, X: np.ndarray, covariance: np.ndarray, noise: g.GraphNoise) -> _Estimate:
        X = np.asarray(X, dtype=float)
        cov = g.spd(np.asarray(covariance, dtype=float))
        return cls(float(stamp), X, poses.inverse(X), cov, g.mount_covariance(X, cov, noise))

    def pose3(self) -> gtsam.Pose3:
        return gtsam.Pose3(self.X)


class OnlineEstimator(PassThroughEstimator):
    """Online hand-eye + floor estimation of X with drift, and the corrected footprint per pose.

    Inputs are buffered as in ``PassThroughEstimator``: joints interpolated at
    each device stamp, odometry at each keyframe's stamp (both held beyond
    their buffers), the latest floor (the config's floor, when it has one,
    wins). A device pose
    whose stream event is not ``ok`` (gap, relocalization) starts a new
    segment: no motion factor spans it.

    Args:
        config: the slamcal config (robot, noise, drift, daemon, floor).
        calibration: calib.yaml's content: X's prior. None: the config's
            ``extrinsic_guess`` (else identity) with a broad prior.
        robot: the kinematics (built from ``config.robot`` when None).
        background: solve on the estimator's own thread; False: the caller
            runs ``solve()``.
        adjust: apply the per-frame floor alignment (False: X only).
        aligned: the inputs are on the device clock already (``run_online`` on
            aligned ``Samples``): no shifts, no online timing. Else robot stamps
            are shifted by calib.yaml's ``time_offset`` / ``joint_latency``,
            which ``estimator.timing.online`` keeps refining (``time.online``).
    """

    def __init__(
        self,
        config: Config,
        calibration: Calibration | None = None,
        robot: RobotModel | None = None,
        background: bool = True,
        adjust: bool = True,
        aligned: bool = False,
    ) -> None:
        super().__init__(config, calibration, robot)
        if aligned:
            self.time_offset = self.joint_latency = 0.0
            self.time_offset_std = self.joint_latency_std = None
            self.timing_source = "aligned"
            self.shifts = Shifts(0.0, 0.0)
        self.clock = OnlineTiming(config.time, self.robot, self.time_offset, self.joint_latency,
                                  self.time_offset_std, self.joint_latency_std, self.timing_source)
        if aligned:
            self.clock.enabled = False
        self.timing_errors = 0
        self.config = config
        self.noise = g.GraphNoise.from_config(config)
        self.adjust = adjust
        if calibration is None:  # the base class has warned when there is no guess either
            calibration = g.guess_calibration(config, self.mount_frame)
        self.prior = calibration
        self._prior_X = np.asarray(calibration.mount_T_device.matrix(), dtype=float)
        self._estimate = _Estimate.of(math.nan, self._prior_X, g.prior_covariance(calibration), self.noise)
        self._config_floor = (
            None if config.floor is None else np.array([*config.floor.normal, config.floor.offset], dtype=float)
        )
        self.lag = float(config.daemon.lag)
        self._selector = g.KeyframeSelector(config.daemon.keyframe_interval)
        max_pending = max(8, int(2 * self.lag / max(config.daemon.keyframe_interval, 1e-3)))
        self._pending: collections.deque[g.Keyframe] = collections.deque(maxlen=max_pending)
        self._segment = 0
        self._odom_buffer: collections.deque[tuple[float, np.ndarray]] = collections.deque()
        self._prev_frame: tuple[float, np.ndarray] | None = None
        # Answer-path caches: the floor's terms per plane, the estimate last checked for a change.
        self._floor_src: object = None
        self._floor_cached: tuple[np.ndarray | None, g.FloorTerms | None] = (None, None)
        self._checked_est: _Estimate | None = None
        # Solver state (solve path only, under _solve_lock).
        self._solve_lock = threading.Lock()
        self._smoother: gtsam.IncrementalFixedLagSmoother | None = None
        self._prev_kf: g.Keyframe | None = None
        self._k = -1
        self._restart_failed = False
        # Counters (health).
        self.keyframes = 0
        self.solver_failures = 0
        self.last_failure: str | None = None
        self.rebuilds = 0
        self.dropped_keyframes = 0
        self.rejected_keyframes = 0
        self.answered = 0
        self.solve_seconds: collections.deque[float] = collections.deque(maxlen=TIMING_WINDOW)
        self._residuals: dict[str, float] = {}
        self._published_X = self._prior_X
        # Background solver.
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if background:
            self.start()

    # ------------------------------------------------------------------ thread

    @property
    def background(self) -> bool:
        """True while the estimator's own solver thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        """Start the background solver thread (idempotent)."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="slamcal-online-solver", daemon=True)
        self._thread.start()

    def close(self, timeout: float = 5.0) -> None:
        """Stop the background solver thread (keyframes still pending stay pending)."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(0.5)
            self._wake.clear()
            try:
                self.solve()
            except Exception:  # noqa: BLE001 - the solver thread must survive anything
                log.exception("online solver: unexpected error")
            self.update_timing()

    def update_timing(self) -> bool:
        """Refine the clock offset and joint latency when due (solver thread); True when they changed."""
        clock = self.clock
        try:
            if not clock.due() or not clock.update():
                return False
        except Exception:  # noqa: BLE001 - a failed refinement keeps the values in use
            self.timing_errors += 1
            if self.timing_errors <= 10 or self.timing_errors % 100 == 0:
                log.exception("online timing: refinement failed (%d so far)", self.timing_errors)
            return False
        so, sl = clock.stds()
        self.time_offset, self.joint_latency = clock.offset, clock.latency
        self.time_offset_std, self.joint_latency_std = so, sl
        self.timing_source = clock.source
        self.shifts = clock.shifts  # one assignment: the answer path sees both shifts change together
        return True

    def on_joints(self, joints: JointSample) -> None:
        """Joint positions in (buffered at their robot stamps; also kept for the online timing)."""
        super().on_joints(joints)
        if joints.event == Event.CLOCK_RESET:
            self.clock.restart("joints")
        self.clock.add_joints(float(joints.stamp), self._latest)

    def on_map_segment(self, segment: int) -> None:
        """The device's map changed (a navigation map decided it, e.g. after a tracking loss).

        The floor held becomes that map's (the base class); the device's rotations start over for the
        online timing (the turn between two maps is no motion), and no motion factor spans the change.
        """
        changed = int(segment) != self._map_segment
        super().on_map_segment(segment)
        if changed:
            self.clock.restart("device", clock_reset=False)
            self._segment += 1

    # ------------------------------------------------------------------ inputs

    def on_odom(self, odom: OdomSample) -> None:
        """Odometry in: ``odom_T_footprint``, buffered like the joints (interpolated at keyframes)."""
        super().on_odom(odom)
        if odom.event == Event.CLOCK_RESET:
            self.clock.restart("odom")
        T = np.asarray(odom.odom_T_footprint, dtype=float)
        self.clock.add_odom(float(odom.stamp), T[:3, :3])
        buf = self._odom_buffer
        if buf and odom.stamp <= buf[-1][0]:
            buf.clear()  # a clock jump back: start the buffer over
        buf.append((float(odom.stamp), T))  # robot stamps: odom_at shifts the stamp it looks up
        while len(buf) > 2 and buf[0][0] < odom.stamp - self.BUFFER_SECONDS:
            buf.popleft()

    def odom_at(self, stamp: float) -> np.ndarray:
        """``odom_T_footprint`` at a device stamp: interpolated between buffered samples, else the nearest held."""
        buf = self._odom_buffer
        if not buf:
            return np.eye(4)
        stamp = stamp - self.shifts.odom_at(stamp)
        if stamp <= buf[0][0]:
            return buf[0][1]
        if stamp >= buf[-1][0]:
            return buf[-1][1]
        for i in range(len(buf) - 1, 0, -1):
            t0, T0 = buf[i - 1]
            t1, T1 = buf[i]
            if t0 <= stamp <= t1:
                if stamp == t1:
                    return T1
                return poses.interpolate(np.array([t0, t1]), np.stack([T0, T1]), np.array([stamp]))[0]
        return buf[-1][1]

    def floor_plane(self) -> np.ndarray | None:
        """The floor in map, (4,) [a, b, c, d] with a unit normal, or None."""
        return self._floor_terms()[0]

    def _floor_terms(self) -> tuple[np.ndarray | None, g.FloorTerms | None]:
        """The floor (as ``floor_plane``) and its answer-path terms, recomputed only when the plane changes.

        ``on_floor`` and ``restore`` replace ``self._floor`` (never mutate it): its identity is the cache key.
        """
        src = self._config_floor if self._config_floor is not None else self._floor
        if src is not self._floor_src:
            plane = None if src is None else np.asarray(src, dtype=float)
            self._floor_cached = (plane, g.FloorTerms.of(plane, self.noise))
            self._floor_src = src
        return self._floor_cached

    def on_device_pose(self, pose: DevicePose) -> FootprintEstimate:
        """The corrected footprint at the pose's stamp, from the latest estimate (no solve here)."""
        stamp = float(pose.stamp)
        map_T_device = np.asarray(pose.map_T_device, dtype=float)
        F = self.robot.footprint_T_mount(self.joints_at(stamp))
        if pose.event != Event.OK:
            self._segment += 1
            if pose.event != Event.GAP:  # a relocalization or a clock reset: the window starts over
                self.clock.restart("device", clock_reset=pose.event == Event.CLOCK_RESET)
                self.shifts = self.clock.shifts
        self.clock.add_device(stamp, map_T_device[:3, :3])
        rate = 0.0
        if self._prev_frame is not None and stamp > self._prev_frame[0]:
            rate = g.mount_rate_step(self._prev_frame[0], self._prev_frame[1], stamp, F)
        self._prev_frame = (stamp, F)
        floor, terms = self._floor_terms()
        if self._selector.offer(stamp, self._segment):
            kf = g.Keyframe(stamp, map_T_device.copy(), self.odom_at(stamp) @ F, F, floor, self._segment, rate)
            if len(self._pending) == self._pending.maxlen:
                self.dropped_keyframes += 1
            self._pending.append(kf)
            self._wake.set()
        est = self._estimate
        self.poses += 1
        self.answered += 1
        self._last_stamp = stamp
        self._frame = pose.frame_id or self._frame
        T, cov = g.footprint_one(map_T_device, F, est.X_inv, est.mount_cov, self.noise,
                                 terms if self.adjust else None, rate)
        changed = self._calibration_changed(est)
        return FootprintEstimate(stamp, self._frame, T, cov, changed, stamp_ns=pose.stamp_ns,
                                 robot_stamp=stamp - self.shifts.odom_at(stamp))

    def footprint(
        self, map_T_device: np.ndarray, footprint_T_mount: np.ndarray, floor: np.ndarray | None,
        est: _Estimate | None = None, mount_rate: float = 0.0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """One footprint and its ROS covariance from an estimate (default: the latest).

        The batch functions (``graph.correct_footprints``, ``graph.footprint_covariances``)
        with N = 1: the reference that the answer path (``graph.footprint_one``) equals.
        """
        est = est or self._estimate
        D = map_T_device[None]
        F = footprint_T_mount[None]
        map_T_mount = D @ est.X_inv
        pred = map_T_mount @ poses.inverse(F)
        out = g.correct_footprints(pred, map_T_mount, floor) if (self.adjust and floor is not None) else pred
        cov = g.footprint_covariances(out, est.X, F, est.covariance, self.noise, floor if self.adjust else None,
                                      np.array([mount_rate]))
        return out[0], cov[0]

    def _calibration_changed(self, est: _Estimate) -> bool:
        """True once per noticeable move of X since the last /calibration (checked once per estimate)."""
        if est is self._checked_est:
            return False  # checked already: a change was reported then, or there was none
        self._checked_est = est
        d = poses.inverse(self._published_X) @ est.X
        if (float(poses.angle_between(np.eye(4), d)) > CHANGED_ROTATION
                or np.linalg.norm(d[:3, 3]) > CHANGED_TRANSLATION):
            self._published_X = est.X
            return True
        return False

    # ------------------------------------------------------------------ solve path

    def pending(self) -> int:
        """Keyframes waiting for the solver."""
        return len(self._pending)

    def solve(self) -> int:
        """Add every pending keyframe to the smoother; returns how many. Never raises a GTSAM error."""
        n = 0
        with self._solve_lock:
            while self._pending:
                kf = self._pending.popleft()
                t0 = time.perf_counter()
                self._add_keyframe(kf)
                self.solve_seconds.append(time.perf_counter() - t0)
                n += 1
        return n

    def _new_smoother(self) -> gtsam.IncrementalFixedLagSmoother:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(0.05)
        params.relinearizeSkip = 1
        params.findUnusedFactorSlots = True  # reuse the slots of marginalised factors (see the module docstring)
        return gtsam.IncrementalFixedLagSmoother(self.lag, params)

    def _keyframe_factors(self, key_prev: int, key: int, prev: g.Keyframe, kf: g.Keyframe,
                          est: _Estimate) -> gtsam.NonlinearFactorGraph:
        """The factors a keyframe adds (a seam for tests)."""
        return g.keyframe_factors(key_prev, key, prev, kf, est.pose3(), self.noise)

    def _add_keyframe(self, kf: g.Keyframe) -> None:
        if not kf.finite():
            self.rejected_keyframes += 1
            return
        est = self._estimate
        prev = self._prev_kf
        if self._smoother is None or prev is None or kf.stamp <= prev.stamp:
            self._start(kf, est)
            return
        key_prev, key = g.x_key(self._k), g.x_key(self._k + 1)
        graph = self._keyframe_factors(key_prev, key, prev, kf, est)
        values = gtsam.Values()
        values.insert(key, est.pose3())
        try:
            self._smoother.update(graph, values, {key: kf.stamp})
            new = self._read(key, kf.stamp, est)
        except (RuntimeError, ValueError) as exc:
            self._fail(kf, est, exc)
            return
        self._k += 1
        self._prev_kf = kf
        self._estimate = new
        self.keyframes += 1
        self._residual_update(graph, key)
        factors = self._smoother.getFactors()
        empty = factors.size() - factors.nrFactors()
        if empty > MAX_EMPTY_SLOTS and empty > factors.nrFactors():
            self._compact(kf, est)

    def _read(self, key: int, stamp: float, before: _Estimate) -> _Estimate:
        """The estimate at ``key``, checked (raises ValueError for a non-finite or runaway one)."""
        assert self._smoother is not None
        X = np.asarray(self._smoother.calculateEstimatePose3(key).matrix(), dtype=float)
        cov = np.asarray(self._smoother.marginalCovariance(key), dtype=float)
        if not (np.all(np.isfinite(X)) and np.all(np.isfinite(cov))):
            raise ValueError("non-finite estimate")
        step = poses.inverse(before.X) @ X
        if float(poses.angle_between(np.eye(4), step)) > MAX_STEP_ROTATION or (
            np.linalg.norm(step[:3, 3]) > MAX_STEP_TRANSLATION
        ):
            raise ValueError("runaway estimate: X jumped in one keyframe")
        if np.min(np.linalg.eigvalsh(0.5 * (cov + cov.T))) <= 0.0:
            raise ValueError("covariance not positive definite")
        return _Estimate.of(stamp, X, cov, self.noise)

    def _start(self, kf: g.Keyframe, est: _Estimate) -> bool:
        """A fresh smoother whose first keyframe has the estimate (or calibration) as its prior."""
        self._smoother = self._new_smoother()
        self._k += 1
        key = g.x_key(self._k)
        cov = est.covariance
        if math.isfinite(est.stamp):
            dt = min(max(kf.stamp - est.stamp, 0.0), MAX_DOWNTIME)
            cov = cov + np.diag(self.noise.drift_sigmas(dt) ** 2)
        graph = gtsam.NonlinearFactorGraph()
        graph.add(g.pose_prior(key, est.pose3(), cov))
        floor = g.floor_contact_factor(key, kf, self.noise)
        if floor is not None:
            graph.add(floor)
        values = gtsam.Values()
        values.insert(key, est.pose3())
        try:
            self._smoother.update(graph, values, {key: kf.stamp})
            new = self._read(key, kf.stamp, est)
        except (RuntimeError, ValueError) as exc:
            self.solver_failures += 1
            self.last_failure = f"{type(exc).__name__}: {' '.join(str(exc).split())[:160]}"
            log.warning("online solver: restart failed (%s); waiting for the next keyframe", self.last_failure)
            self._smoother = None
            self._prev_kf = None
            self._restart_failed = True
            return False
        self._restart_failed = False
        self._prev_kf = kf
        self._estimate = new
        self.keyframes += 1
        return True

    def _fail(self, kf: g.Keyframe, est: _Estimate, exc: Exception) -> None:
        self.solver_failures += 1
        self.last_failure = f"{type(exc).__name__}: {' '.join(str(exc).split())[:160]}"
        log.warning("online solver failed at keyframe %.3f s (%s): rebuilding from the last estimate",
                    kf.stamp, self.last_failure)
        self.rebuilds += 1
        # The failing keyframe's factors are dropped; the rebuilt smoother starts at it, from the
        # last good estimate and covariance.
        self._estimate = est
        self._start(kf, est)

    def _compact(self, kf: g.Keyframe, est: _Estimate) -> None:
        """Rebuild the smoother from its own live factors at the current estimate (drops iSAM2's empty slots)."""
        assert self._smoother is not None
        old = self._smoother
        try:
            factors_all = old.getFactors()
            graph = gtsam.NonlinearFactorGraph()
            for i in range(factors_all.size()):
                f = factors_all.at(i)
                if f is not None:
                    graph.add(f)
            values = old.calculateEstimate()
            stamps = {int(k): float(t) for k, t in old.timestamps().items()}
            fresh = self._new_smoother()
            fresh.update(graph, values, stamps)
            self._smoother = fresh
            self._read(g.x_key(self._k), kf.stamp, self._estimate)
        except (RuntimeError, ValueError) as exc:
            self._fail(kf, est, exc)
        self.rebuilds += 1

    def _residual_update(self, graph: gtsam.NonlinearFactorGraph, key: int) -> None:
        """Running RMS of the new keyframe's residuals (health), cheap and never raising."""
        try:
            assert self._smoother is not None
            values = self._smoother.calculateEstimate()
            for i in range(graph.size()):
                f = graph.at(i)
                if isinstance(f, gtsam.BetweenFactorPose3):
                    continue
                e = np.asarray(f.unwhitenedError(values), dtype=float)
                if len(e) == 6:
                    self._ema("motion_rotation_rms_rad", float(np.linalg.norm(e[:3])))
                    self._ema("motion_translation_rms_m", float(np.linalg.norm(e[3:])))
                elif len(e) == 3:
                    self._ema("floor_height_rms_m", abs(float(e[0])))
                    self._ema("floor_tilt_rms_rad", float(np.linalg.norm(e[1:])))
        except (RuntimeError, ValueError, TypeError):
            pass

    def _ema(self, name: str, value: float, alpha: float = 0.05) -> None:
        old = self._residuals.get(name)
        sq = value * value if old is None else (1 - alpha) * old * old + alpha * value * value
        self._residuals[name] = math.sqrt(sq)

    # ------------------------------------------------------------------ outputs

    def extrinsic(self) -> tuple[float, gtsam.Pose3, np.ndarray]:
        """The latest (stamp, X, tangent covariance [rot; trans])."""
        est = self._estimate
        return est.stamp, est.pose3(), est.covariance

    def calibration(self) -> CalibrationEstimate:
        """The current X (with drift) and its covariance in ROS order, mount axes (tx..rz)."""
        est = self._estimate
        cov = covariance_in_mount_axes(est.pose3(), est.covariance)
        stamp = est.stamp if math.isfinite(est.stamp) else self._last_stamp
        return CalibrationEstimate(float(stamp), self.mount_frame, est.X, cov, self.timing())

    def current_calibration(self) -> Calibration:
        """The current X as a ``Calibration`` (for calib.yaml)."""
        est = self._estimate
        X = est.pose3()
        return Calibration(self.mount_frame, X, covariance_in_mount_axes(X, est.covariance),
                           dict(self.prior.observability), {"drift": self.drift().tolist(), "stamp": est.stamp})

    def drift(self) -> np.ndarray:
        """``Logmap(X_calibration^-1 X_now)`` [rot rad; trans m]: how far X moved from its prior."""
        return g.tangent_of(gtsam.Pose3(self._prior_X), self._estimate.pose3())

    def health(self) -> dict[str, Any]:
        if self.poses == 0:
            state = "waiting"
        elif self._last_joint_stamp is None or not math.isfinite(self._estimate.stamp):
            state = "degraded"  # no joints yet (standing pose), or no solved estimate yet
        elif self._smoother is None and self._restart_failed:
            state = "degraded"  # the solver could not restart: X held at its last estimate
        else:
            state = "ok"
        times = list(self.solve_seconds)[-200:]
        d = self.drift()
        return {
            "state": state,
            "kind": "online (fixed-lag iSAM2, X with drift, per-frame floor alignment)",
            "x_source": self.source,
            "poses": self.poses + self.restored_poses,
            "time_offset_s": self.time_offset,
            "joint_latency_s": self.joint_latency,
            "timing": {**self.clock.summary(), **self.timing(), "errors": self.timing_errors},
            "keyframes": self.keyframes,
            "pending_keyframes": len(self._pending),
            "dropped_keyframes": self.dropped_keyframes,
            "rejected_keyframes": self.rejected_keyframes,
            "solver_failures": self.solver_failures,
            "last_solver_failure": self.last_failure,
            "rebuilds": self.rebuilds,
            "solve_ms_mean": 1e3 * float(np.mean(times)) if times else None,
            "solve_ms_max": 1e3 * float(np.max(times)) if times else None,
            "drift_rotation_rad": float(np.linalg.norm(d[:3])),
            "drift_translation_m": float(np.linalg.norm(d[3:])),
            "joints_age_s": self.joints_age(),
            "floor": None if self.floor_plane() is None else [float(v) for v in self.floor_plane()],  # type: ignore[union-attr]
            "residuals": dict(self._residuals),
        }

    def state(self) -> dict[str, Any]:
        est = self._estimate
        return {
            "format": STATE_FORMAT,
            "stamp": float(est.stamp) if math.isfinite(est.stamp) else None,
            "mount_T_device": poses.to_tq_dict(est.X),
            "covariance": [[float(v) for v in row] for row in est.covariance],  # GTSAM tangent [rot; trans]
            "prior_mount_T_device": poses.to_tq_dict(self._prior_X),
            "drift": [float(v) for v in self.drift()],
            "x_source": self.source,
            "keyframes": self.keyframes,
            "solver_failures": self.solver_failures,
            "poses": self.poses + self.restored_poses,
            "last_stamp": self._last_stamp,
            "map_frame": self._frame,
            "joints": {k: float(v) for k, v in self._latest.items()},
            "floor": self._floor,
            "timing": self.clock.state(),
        }

    def restore(self, state: dict[str, Any]) -> None:
        """Resume from ``state()``'s output. Raises ValueError (refused) for another format or bad numbers."""
        if int(state.get("format", -1)) != STATE_FORMAT:
            raise ValueError(f"state format {state.get('format')!r}, expected {STATE_FORMAT}")
        X = poses.from_tq_dict(state["mount_T_device"])
        cov = np.asarray(state["covariance"], dtype=float).reshape(6, 6)
        if not np.all(np.isfinite(cov)) or np.min(np.linalg.eigvalsh(0.5 * (cov + cov.T))) <= 0.0:
            raise ValueError("covariance not finite or not positive definite")
        prior_X = poses.from_tq_dict(state["prior_mount_T_device"])
        if self._explicit:
            d = poses.inverse(prior_X) @ self._prior_X
            if float(poses.angle_between(np.eye(4), d)) > 1e-6 or np.linalg.norm(d[:3, 3]) > 1e-6:
                log.info("state started from another calibration: the calibration given now wins")
                self.restored_poses = int(state.get("poses", 0))
                return
        stamp = state.get("stamp")
        with self._solve_lock:
            self._estimate = _Estimate.of(math.nan if stamp is None else float(stamp), X, cov, self.noise)
            self._prior_X = prior_X
            self._published_X = X
            self._smoother = None
            self._prev_kf = None
            self._pending.clear()
        self._selector.reset()
        self._segment += 1
        self.X, self._X_inv = X, poses.inverse(X)
        self.source = f"state ({state.get('x_source', '?')})"
        self.restored_poses = int(state.get("poses", 0))
        self._last_stamp = float(state.get("last_stamp", 0.0) or 0.0)
        self._frame = str(state.get("map_frame", "map"))
        joints = state.get("joints") or {}
        self._latest = {str(k): float(v) for k, v in joints.items() if self.robot.has_joint(str(k))}
        floor = state.get("floor")
        self._floor = None if floor is None else [float(v) for v in floor]
        timing = state.get("timing")
        if timing is not None and self.clock.enabled and self.timing_source != "calibration":
            # A calib.yaml's timing given now wins, as its X does; else resume the saved estimate.
            try:
                self.clock.restore(timing)
            except (KeyError, TypeError, ValueError) as exc:
                log.warning("state: timing not restored (%s): the configured values stay", exc)
            else:
                self.time_offset, self.joint_latency = self.clock.offset, self.clock.latency
                self.time_offset_std, self.joint_latency_std = self.clock.stds()
                self.timing_source = self.clock.source
                self.shifts = self.clock.shifts


def run_online(
    samples: Samples,
    config: Config,
    calibration: Calibration | None,
    robot: RobotModel | None = None,
    estimator: OnlineEstimator | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Feed a session to an ``OnlineEstimator`` in stamp order, as the daemon does, and collect its answers.

    For each sample: its joints (``on_joints``), its odometry (``on_odom``),
    the floor when it changes (``on_floor``), then the device pose
    (``on_device_pose``, event ``gap`` at a new segment); after each pose the
    pending keyframes are solved at once (an ideal daemon whose solver keeps up).

    Args:
        samples: the session (with kinematics: ``joint_positions``).
        config: the slamcal config.
        calibration: X's prior (None: the config's guess).
        robot: the kinematics (built from ``config.robot`` when None).
        estimator: an estimator to drive (built with ``background=False`` when None).

    Returns:
        (stamps (N,), map_T_footprint (N, 4, 4), covariances (N, 6, 6) in ROS order, map axes).

    Raises:
        SessionError: the samples have no kinematics (a two-trajectory session).
    """
    if samples.footprint_T_mount is None or samples.joint_positions is None:
        raise SessionError("run_online needs a session with robot kinematics (config robot.urdf)")
    est = estimator or OnlineEstimator(config, calibration, robot, background=False, aligned=True)
    N = len(samples)
    out = np.empty((N, 4, 4))
    covs = np.empty((N, 6, 6))
    names = tuple(samples.joint_names)
    seg = np.asarray(samples.segment)
    last_floor: np.ndarray | None = None
    odom = samples.odom_T_footprint
    for k in range(N):
        stamp = float(samples.stamps[k])
        est.on_joints(JointSample(stamp, names, samples.joint_positions[k]))
        if odom is not None:
            est.on_odom(OdomSample(stamp, "odom", "footprint", odom[k]))
        if samples.floor is not None:
            plane = samples.floor[k]
            if last_floor is None or not np.array_equal(plane, last_floor):
                est.on_floor(FloorSample(stamp, plane))
                last_floor = plane
        event = Event.OK if k == 0 or seg[k] == seg[k - 1] else Event.GAP
        answer = est.on_device_pose(DevicePose(stamp, samples.map_frame, samples.map_T_device[k], event))
        out[k] = answer.map_T_footprint
        covs[k] = answer.covariance_ros
        if not est.background:
            est.solve()
    return samples.stamps.copy(), out, covs


__all__ = ["OnlineEstimator", "run_online"]
