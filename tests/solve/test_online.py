"""The online estimator (estimator.solve.online) and the shared graph pieces (estimator.solve.graph).

Real GTSAM, real Pinocchio, sessions from the simulator (Pepper). Tolerances:
the device pose noise is 1 mm / 0.5 mrad and the floor's tilt noise 1 mrad,
which with the mount ~1.2 m above the floor put the aligned footprint's
horizontal error at a few millimetres; joint lag in the swing scenario (0.15 s)
leaves about 2 cm that the floor cannot see (the yaw part of the lag).
The drift tests use a 180 s drift session (the scenario's 2 deg of slip then
happens in 2.4 minutes instead of 8: harder to follow, quicker to run).
"""

from __future__ import annotations

import math
import time

import gtsam
import numpy as np
import pytest
import yaml

from estimator.config import Config
from estimator.core import poses
from estimator.core.calibration import Calibration
from estimator.core.interface import DevicePose, Estimator, FloorSample, JointSample, OdomSample
from estimator.core.samples import Samples
from estimator.io.calibfile import read_calibration
from estimator.sim.metrics import horizontal_errors
from estimator.solve import graph as g
from estimator.solve import online
from estimator.solve.online import OnlineEstimator, run_online
from tests.support.loaded import Loaded


def uncorrected(s: Loaded, calibration: Calibration) -> np.ndarray:
    X = np.asarray(calibration.mount_T_device.matrix())
    pred, _ = g.predict_footprints(s.samples.map_T_device, X, s.samples.footprint_T_mount)
    return pred


def rotation_error_deg(A: np.ndarray, B: np.ndarray) -> float:
    return math.degrees(float(poses.angle_between(A, B)))


# ------------------------------------------------------------------ acceptance


def test_swing_online_footprint_beats_the_uncorrected_one(swing):
    cal = read_calibration(swing.folder / "calibration_supplied.yaml")
    stamps, T, cov = run_online(swing.samples, swing.config, cal)
    err = horizontal_errors(T, swing.truth_footprint, swing.floor)
    err_raw = horizontal_errors(uncorrected(swing, cal), swing.truth_footprint, swing.floor)
    assert np.array_equal(stamps, swing.samples.stamps)
    assert err.max() < 0.10, f"online max horizontal error {err.max():.3f} m"
    assert err_raw.max() > 0.30, f"uncorrected max horizontal error {err_raw.max():.3f} m"
    assert np.all(np.isfinite(cov)) and np.all(np.linalg.eigvalsh(cov) > 0)


def test_drift_online_tracks_the_slipping_strap(drift):
    cal = read_calibration(drift.folder / "truth" / "extrinsic.yaml")  # X at the start
    est = OnlineEstimator(drift.config, cal, background=False)
    _, T, _ = run_online(drift.samples, drift.config, cal, estimator=est)
    err = horizontal_errors(T, drift.truth_footprint, drift.floor)
    rms = float(np.sqrt(np.mean(err**2)))
    assert rms < 0.02, f"online RMS horizontal error {rms:.4f} m"
    X_end = est.calibration().mount_T_device
    assert rotation_error_deg(X_end, drift.truth_X[-1]) < 0.3
    # It did follow: the strap slipped by more than the tolerance.
    assert rotation_error_deg(drift.truth_X[0], drift.truth_X[-1]) > 1.0
    assert est.health()["solver_failures"] == 0 and est.health()["state"] == "ok"


# ------------------------------------------------------------------ failures


class _Failing(OnlineEstimator):
    """Once, at keyframe ``at``, adds only a floor factor on the new X: an indeterminate system."""

    at = 20

    def _keyframe_factors(self, key_prev, key, prev, kf, est):
        if self.keyframes == self.at:
            graph = gtsam.NonlinearFactorGraph()
            graph.add(g.floor_contact_factor(key, kf, self.noise))
            return graph
        return super()._keyframe_factors(key_prev, key, prev, kf, est)


def test_a_gtsam_failure_is_recovered_and_counted(swing):
    cal = read_calibration(swing.folder / "calibration_supplied.yaml")
    est = _Failing(swing.config, cal, background=False)
    _, T, _ = run_online(swing.samples, swing.config, cal, estimator=est)
    health = est.health()
    assert health["solver_failures"] == 1
    assert "Indetermina" in health["last_solver_failure"]
    assert health["rebuilds"] >= 1 and health["state"] == "ok"
    assert est.keyframes > 60  # it went on after the failure
    err = horizontal_errors(T, swing.truth_footprint, swing.floor)
    assert err.max() < 0.10


def test_a_non_finite_keyframe_is_rejected_before_gtsam(swing):
    cal = read_calibration(swing.folder / "calibration_supplied.yaml")
    est = OnlineEstimator(swing.config, cal, background=False)
    part = swing.samples.select(np.arange(len(swing.samples)) < 300)
    run_online(part, swing.config, cal, estimator=est)
    bad = np.full((4, 4), np.nan)
    est.on_device_pose(DevicePose(float(part.stamps[-1]) + 1.0, "map", bad))
    est.solve()
    h = est.health()
    assert h["rejected_keyframes"] == 1 and h["solver_failures"] == 0
    assert np.all(np.isfinite(est.calibration().mount_T_device))


# ------------------------------------------------------------------ bounded cost


def _repeated(samples: Samples, times: int) -> Samples:
    """The session played ``times`` times in a row (later copies shifted in time; each a new segment)."""
    span = samples.duration + 1.0
    n = len(samples)
    parts = [np.arange(n)] * times

    def cat(a):
        return None if a is None else np.concatenate([a[p] for p in parts])

    return Samples(
        stamps=np.concatenate([samples.stamps + i * span for i in range(times)]),
        map_T_device=cat(samples.map_T_device),
        odom_T_mount=cat(samples.odom_T_mount),
        footprint_T_mount=cat(samples.footprint_T_mount),
        floor=cat(samples.floor),
        segment=np.concatenate([samples.segment + 1000 * i for i in range(times)]),
        joint_names=samples.joint_names,
        joint_positions=cat(samples.joint_positions),
        odom_T_footprint=cat(samples.odom_T_footprint),
        map_frame=samples.map_frame,
        mount_frame=samples.mount_frame,
    )


def _record_sizes(est: OnlineEstimator) -> list[int]:
    """Wraps ``est._add_keyframe`` to record the smoother's factor-list size (slots) after each keyframe."""
    sizes: list[int] = []
    original = est._add_keyframe

    def add(kf):
        original(kf)
        if est._smoother is not None:
            sizes.append(est._smoother.getFactors().size())

    est._add_keyframe = add  # type: ignore[method-assign]
    return sizes


def test_per_update_cost_and_graph_size_do_not_grow(drift):
    cal = read_calibration(drift.folder / "truth" / "extrinsic.yaml")
    long = _repeated(drift.samples, 3)  # 9 minutes, ~1080 keyframes
    est = OnlineEstimator(drift.config, cal, background=False)
    sizes = _record_sizes(est)
    run_online(long, drift.config, cal, estimator=est)
    times = np.asarray(est.solve_seconds)
    window = int(drift.config.daemon.lag / drift.config.daemon.keyframe_interval)
    assert len(times) > 800 and est.health()["solver_failures"] == 0
    first = times[window + 20: window + 220].mean()  # once the window is full
    last = times[-200:].mean()
    assert last / first < 3.0, f"solve time grew: {1e3 * first:.2f} ms -> {1e3 * last:.2f} ms"
    # The smoother's factor list stays at the window's size (about three factors per keyframe):
    # new factors reuse the slots that marginalisation empties, so no rebuild was ever needed.
    assert max(sizes) < 4 * (window + 2), max(sizes)
    assert max(sizes[-300:]) <= max(sizes[window + 20: window + 320])
    assert est.rebuilds == 0


class _NoSlotReuse(OnlineEstimator):
    """A smoother that never reuses empty factor slots (iSAM2's plain default)."""

    def _new_smoother(self):
        smoother = super()._new_smoother()
        params = smoother.params()
        params.findUnusedFactorSlots = False
        return gtsam.IncrementalFixedLagSmoother(self.lag, params)


def test_empty_factor_slots_that_pile_up_are_compacted(drift, monkeypatch):
    monkeypatch.setattr(online, "MAX_EMPTY_SLOTS", 100)
    cal = read_calibration(drift.folder / "truth" / "extrinsic.yaml")
    est = _NoSlotReuse(drift.config, cal, background=False)
    assert not est._new_smoother().params().findUnusedFactorSlots
    sizes = _record_sizes(est)
    _, T, _ = run_online(drift.samples, drift.config, cal, estimator=est)
    window = int(drift.config.daemon.lag / drift.config.daemon.keyframe_interval)
    h = est.health()
    assert h["solver_failures"] == 0 and h["rebuilds"] >= 2
    # Bounded by the rebuilds: live factors (~3 per keyframe) + at most max(100, live) empty slots.
    assert max(sizes) <= 2 * 4 * (window + 2) + 1, max(sizes)
    # The rebuild keeps the factors (relinearised at the current estimate): the answers stay within
    # a millimetre of those of a smoother that reuses its slots (the footprint noise is a few mm).
    ref = OnlineEstimator(drift.config, cal, background=False)
    _, T_ref, _ = run_online(drift.samples, drift.config, cal, estimator=ref)
    assert np.max(np.linalg.norm(T[:, :3, 3] - T_ref[:, :3, 3], axis=1)) < 1e-3
    X, X_ref = est.calibration().mount_T_device, ref.calibration().mount_T_device
    assert rotation_error_deg(X, X_ref) < 0.01
    assert np.linalg.norm(X[:3, 3] - X_ref[:3, 3]) < 1e-3


# ------------------------------------------------------------------ state, threads, protocol


def test_state_round_trips_and_a_restart_resumes_as_accurate(drift):
    cal = read_calibration(drift.folder / "truth" / "extrinsic.yaml")
    s = drift.samples
    half = len(s) * 2 // 3
    first, second = s.select(np.arange(len(s)) < half), s.select(np.arange(len(s)) >= half)
    est1 = OnlineEstimator(drift.config, cal, background=False)
    _, T1, _ = run_online(first, drift.config, cal, estimator=est1)
    state = yaml.safe_load(yaml.safe_dump(est1.state()))  # what the state file keeps
    est2 = OnlineEstimator(drift.config, cal, background=False)
    est2.restore(state)
    assert np.allclose(est2.calibration().mount_T_device, est1.calibration().mount_T_device, atol=1e-9)
    _, T2, _ = run_online(second, drift.config, cal, estimator=est2)
    e1 = horizontal_errors(T1, drift.truth_footprint[:half], drift.floor)
    e2 = horizontal_errors(T2, drift.truth_footprint[half:], drift.floor)
    n5 = int(5 * 30)  # five seconds of poses
    before, after = e1[-n5:].max(), e2[:n5].max()
    assert after < max(1.5 * before, 0.005), f"after restart {after:.4f} m, before {before:.4f} m"
    # Without the state, a restart would start from the un-slipped calibration.
    fresh = OnlineEstimator(drift.config, cal, background=False)
    X_fresh = fresh.calibration().mount_T_device
    assert rotation_error_deg(est2.calibration().mount_T_device, drift.truth_X[half]) < rotation_error_deg(
        X_fresh, drift.truth_X[half])


def test_restore_refuses_a_foreign_state(swing):
    est = OnlineEstimator(swing.config, None, background=False)
    with pytest.raises(ValueError, match="format"):
        est.restore({"mount_T_device": {}})
    state = est.state()
    state["covariance"] = [[float("nan")] * 6] * 6
    with pytest.raises(ValueError, match="covariance"):
        est.restore(state)


def test_a_new_calibration_wins_over_a_state_from_another(swing):
    cal = read_calibration(swing.folder / "calibration_supplied.yaml")
    est = OnlineEstimator(swing.config, None, background=False)  # started from the guess
    run_online(swing.samples.select(np.arange(len(swing.samples)) < 200), swing.config, None, estimator=est)
    est2 = OnlineEstimator(swing.config, cal, background=False)
    est2.restore(est.state())
    assert np.allclose(est2.calibration().mount_T_device, cal.mount_T_device.matrix())


def test_background_solver_answers_at_once_and_catches_up(swing):
    cal = read_calibration(swing.folder / "calibration_supplied.yaml")
    est = OnlineEstimator(swing.config, cal, background=True)
    try:
        assert isinstance(est, Estimator)
        _, T, _ = run_online(swing.samples, swing.config, cal, estimator=est)
        for _ in range(200):
            if est.pending() == 0 and est.keyframes >= 80:
                break
            est._wake.set()
            time.sleep(0.02)
        assert est.pending() == 0 and est.keyframes >= 80
        err = horizontal_errors(T, swing.truth_footprint, swing.floor)
        assert err.max() < 0.10
        cal_now = est.calibration()
        assert cal_now.mount_frame == swing.samples.mount_frame
        assert np.all(np.linalg.eigvalsh(cal_now.covariance_ros) > 0)
    finally:
        est.close()
    assert est._thread is None


def test_health_and_calibration_outputs(swing):
    cal = read_calibration(swing.folder / "calibration_supplied.yaml")
    est = OnlineEstimator(swing.config, cal, background=False)
    assert est.health()["state"] == "waiting"
    run_online(swing.samples.select(np.arange(len(swing.samples)) < 300), swing.config, cal, estimator=est)
    h = est.health()
    assert h["state"] == "ok" and h["keyframes"] > 15 and h["solve_ms_mean"] > 0
    assert set(h["residuals"]) >= {"motion_rotation_rms_rad", "floor_tilt_rms_rad"}
    c = est.calibration()
    assert c.covariance_ros.shape == (6, 6) and np.allclose(c.covariance_ros, c.covariance_ros.T)


def test_run_online_needs_kinematics(swing):
    from estimator.errors import SessionError

    s = swing.samples
    bare = Samples(s.stamps, s.map_T_device, s.odom_T_mount)
    with pytest.raises(SessionError, match="kinematics"):
        run_online(bare, swing.config, None)


# ------------------------------------------------------------------ graph pieces


def test_keyframe_selection_is_the_same_online_and_in_batch():
    rng = np.random.default_rng(0)
    stamps = np.cumsum(rng.uniform(0.01, 0.06, 500))
    segment = (stamps > stamps[250]).astype(int)
    batch = g.select_keyframes(stamps, 0.5, segment)
    sel = g.KeyframeSelector(0.5)
    online_idx = [i for i, (t, s) in enumerate(zip(stamps, segment)) if sel.offer(float(t), int(s))]
    assert batch.tolist() == online_idx
    assert 0 in online_idx and 251 in online_idx  # the first and each new segment's first
    assert np.all(np.diff(stamps[batch])[np.diff(segment[batch]) == 0] >= 0.5 - 1e-9)


def test_footprint_covariance_follows_the_first_order_model():
    """Ad(F X) maps X's tangent onto the footprint's (numerical check), then to ROS axes."""
    rng = np.random.default_rng(1)
    cfg = Config()
    noise = g.GraphNoise.from_config(cfg)
    D = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3))
    X = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3) * 0.1)
    F = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * 0.3), np.array([0.0, 0.0, 1.0]))

    def footprint(xi):
        Xp = X.retract(xi)
        return D.compose(Xp.inverse()).compose(F.inverse())

    M0 = footprint(np.zeros(6))
    J = np.zeros((6, 6))
    for i in range(6):
        e = np.zeros(6)
        e[i] = 1e-6
        J[:, i] = gtsam.Pose3.Logmap(M0.between(footprint(e))) / 1e-6
    Ad = g.adjoint_batch((F.matrix() @ X.matrix())[None])[0]
    assert np.allclose(J, -Ad, atol=1e-5)
    # Only X's covariance (device and kinematics noise set to ~0): ROS covariance = J Ad S Ad^T J^T.
    quiet = g.GraphNoise(np.full(6, 1e-12), np.full(6, 1e-12), noise.floor, 0.0, 0.0, 3.0)
    S = np.diag(rng.uniform(1e-6, 1e-4, 6))
    got = g.footprint_covariances(M0.matrix()[None], X.matrix(), F.matrix()[None], S, quiet)[0]
    from estimator.io.messages import covariance_to_ros

    want = covariance_to_ros(M0.rotation().matrix(), Ad @ S @ Ad.T)
    assert np.allclose(got, want, rtol=1e-9, atol=1e-18)
    # The floor contact conditions height and tilt down to the floor noise.
    n = np.array([0.0, 0.0, 1.0])
    cond = g.footprint_covariances(M0.matrix()[None], X.matrix(), F.matrix()[None], S, quiet,
                                   np.array([*n, 0.0]))[0]
    assert cond[2, 2] <= noise.floor[0] ** 2 + 1e-15
    assert cond[3, 3] <= noise.floor[1] ** 2 + 1e-15 and cond[4, 4] <= noise.floor[2] ** 2 + 1e-15
    assert np.all(np.linalg.eigvalsh(cond) > -1e-15)


def test_prior_is_broad_where_the_calibration_is_undetermined():
    X = gtsam.Pose3(gtsam.Rot3.Expmap(np.array([0.1, -0.2, 0.3])), np.array([0.1, 0.0, 0.1]))
    cov = np.diag([1e-6, 1e-6, 1e6, 1e-8, 1e-8, 1e-8])  # tz undetermined (calibrate writes 1e6)
    obs = {"tx": "motion", "ty": "motion", "tz": "unobservable", "rx": "motion", "ry": "motion", "rz": "motion"}
    P = g.prior_covariance(Calibration("m", X, cov, obs))
    from estimator.core.calibration import covariance_in_mount_axes

    mount = covariance_in_mount_axes(X, P)
    assert mount[2, 2] == pytest.approx(g.BROAD_TRANSLATION**2)
    assert mount[0, 0] == pytest.approx(1e-6) and mount[5, 5] == pytest.approx(1e-8)
    assert np.all(np.linalg.eigvalsh(P) > 0)


def test_drift_factor_sigmas_follow_the_random_walk_rate():
    cfg = Config()
    noise = g.GraphNoise.from_config(cfg)
    f = g.drift_factor(g.x_key(0), g.x_key(1), 4.0, noise)
    sig = f.noiseModel().sigmas()
    assert sig[:3] == pytest.approx([cfg.drift.rotation_rate * 2.0] * 3)
    assert sig[3:] == pytest.approx([cfg.drift.translation_rate * 2.0] * 3)


def test_odometry_is_interpolated_at_the_device_stamp(swing):
    est = OnlineEstimator(swing.config, None, background=False)
    assert np.array_equal(est.odom_at(1.0), np.eye(4))
    T1 = np.eye(4)
    T1[:3, 3] = [1.0, 0.0, 0.0]
    T1[:3, :3] = gtsam.Rot3.Rz(0.4).matrix()
    est.on_odom(OdomSample(10.0, "odom", "base_footprint", np.eye(4)))
    est.on_odom(OdomSample(11.0, "odom", "base_footprint", T1))
    mid = est.odom_at(10.25)
    assert mid[:3, 3] == pytest.approx([0.25, 0.0, 0.0])
    assert math.degrees(float(poses.angle_between(np.eye(4), mid))) == pytest.approx(math.degrees(0.1))
    assert np.array_equal(est.odom_at(12.0), T1) and np.array_equal(est.odom_at(9.0), np.eye(4))


# ------------------------------------------------------------------ the answer path (one pose at a time)


def _random_pose(rng, rot=1.0, trans=1.0) -> np.ndarray:
    return gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * rot), rng.normal(size=3) * trans).matrix()


def _batch_footprint(D, F, X, cov, noise, floor, rate):
    pred, map_T_mount = g.predict_footprints(D[None], X, F[None])
    out = g.correct_footprints(pred, map_T_mount, floor) if floor is not None else pred
    return out[0], g.footprint_covariances(out, X, F[None], cov, noise, floor, np.array([rate]))[0]


def test_the_single_pose_path_equals_the_batch_functions():
    """graph.footprint_one (cached X and floor terms, plain small-matrix math) = the batch functions, N = 1."""
    rng = np.random.default_rng(7)
    noise = g.GraphNoise.from_config(Config())
    planes = [None, np.array([0.0, 0.0, 1.0, -0.1]), np.array([0.02, 0.98, -0.01, 0.3]) * 2.5,
              np.array([1.0, -2.0, 0.5, 1.0]), np.array([0.0, 0.0, 0.0, 1.0]), np.array([np.nan, 0.0, 1.0, 0.0])]
    for trial in range(300):
        D, X, F = _random_pose(rng), _random_pose(rng, 1.0, 0.1), _random_pose(rng, 0.3, 0.5)
        A = rng.normal(size=(6, 6)) * 10.0 ** rng.uniform(-4, -2)
        cov = A @ A.T + 1e-10 * np.eye(6)
        rate = [0.0, 0.4, 3.0][trial % 3]
        plane = planes[trial % len(planes)]
        T_ref, C_ref = _batch_footprint(D, F, X, cov, noise, plane, rate)
        terms = g.FloorTerms.of(plane, noise)
        T, C = g.footprint_one(D, F, poses.inverse(X), g.mount_covariance(X, cov, noise), noise, terms, rate)
        assert np.allclose(T, T_ref, rtol=0, atol=1e-9), trial
        assert np.allclose(C, C_ref, rtol=1e-9, atol=1e-9 * np.abs(C_ref).max()), trial
        assert np.array_equal(C, C.T)
    # An upside-down prediction: the half turn of min_rotation_batch.
    noise_X = np.diag([1e-4] * 6)
    flipped = np.diag([1.0, -1.0, -1.0, 1.0])
    flipped[:3, 3] = [0.3, 0.1, 1.2]
    plane = np.array([0.0, 0.0, 1.0, 0.0])
    T_ref, C_ref = _batch_footprint(flipped, np.eye(4), np.eye(4), noise_X, noise, plane, 0.0)
    T, C = g.footprint_one(flipped, np.eye(4), np.eye(4), g.mount_covariance(np.eye(4), noise_X, noise), noise,
                           g.FloorTerms.of(plane, noise), 0.0)
    assert np.allclose(T, T_ref, atol=1e-9) and np.allclose(C, C_ref, rtol=1e-9, atol=1e-15)
    assert T[2, 2] == pytest.approx(1.0)


def test_unusable_planes_have_no_floor_terms():
    noise = g.GraphNoise.from_config(Config())
    assert g.FloorTerms.of(None, noise) is None
    assert g.FloorTerms.of(np.array([0.0, 0.0, 0.0, 1.0]), noise) is None
    assert g.FloorTerms.of(np.array([0.0, np.inf, 1.0, 0.0]), noise) is None
    t = g.FloorTerms.of(np.array([0.0, 0.0, 2.0, -1.0]), noise)
    assert t.n == pytest.approx([0, 0, 1]) and t.d == pytest.approx(-0.5)


def test_mount_rate_step_equals_the_batch_rates():
    rng = np.random.default_rng(3)
    stamps = np.cumsum(rng.uniform(0.01, 0.05, 100))
    F = np.stack([_random_pose(rng, 0.05, 0.1) for _ in range(100)])
    batch = g.mount_rates(stamps, F)
    step = [0.0] + [g.mount_rate_step(stamps[i - 1], F[i - 1], stamps[i], F[i]) for i in range(1, 100)]
    assert np.allclose(step, batch, rtol=1e-9, atol=1e-9)
    assert g.mount_rate_step(0.0, None, 1.0, F[0]) == 0.0


def test_every_answer_of_a_session_equals_the_batch_reference(swing):
    """On a real session (floor changing, keyframes solving between poses): on_device_pose = footprint()."""
    cal = read_calibration(swing.folder / "calibration_supplied.yaml")
    s = swing.samples.select(np.arange(len(swing.samples)) < 400)
    for adjust in (True, False):
        est = OnlineEstimator(swing.config, cal, background=False, adjust=adjust)
        names = tuple(s.joint_names)
        worst_T = worst_C = 0.0
        plane = None
        for k in range(len(s)):
            stamp = float(s.stamps[k])
            est.on_joints(JointSample(stamp, names, s.joint_positions[k]))
            if s.floor is not None and k % 30 == 0:  # a new plane now and then, alternately tilted
                tilt = np.array([0.02, -0.01, 0.0, 0.01]) if k % 60 == 0 else np.zeros(4)
                plane = s.floor[k] + tilt
                est.on_floor(FloorSample(stamp, plane))
            prev = est._prev_frame
            answer = est.on_device_pose(DevicePose(stamp, "map", s.map_T_device[k]))
            F = est._prev_frame[1]
            rate = 0.0 if prev is None else g.mount_rate_step(prev[0], prev[1], stamp, F)
            T_ref, C_ref = est.footprint(s.map_T_device[k], F, plane, mount_rate=rate)
            worst_T = max(worst_T, float(np.abs(answer.map_T_footprint - T_ref).max()))
            worst_C = max(worst_C, float(np.abs(answer.covariance_ros - C_ref).max() / np.abs(C_ref).max()))
            est.solve()
        assert est.keyframes > 20 and s.floor is not None
        assert worst_T < 1e-9 and worst_C < 1e-9, (adjust, worst_T, worst_C)


def test_the_calibration_change_is_reported_once_per_move(swing):
    cal = read_calibration(swing.folder / "calibration_supplied.yaml")
    est = OnlineEstimator(swing.config, cal, background=False)
    D = np.eye(4)
    assert not est.on_device_pose(DevicePose(1.0, "map", D)).calibration_changed
    moved = est._estimate.X.copy()
    moved[:3, 3] += [0.01, 0.0, 0.0]
    est._estimate = online._Estimate.of(2.0, moved, est._estimate.covariance, est.noise)
    flags = [est.on_device_pose(DevicePose(1.0 + 0.1 * i, "map", D)).calibration_changed for i in range(1, 4)]
    assert flags == [True, False, False]
    est._estimate = online._Estimate.of(3.0, moved, est._estimate.covariance, est.noise)  # a new, unmoved estimate
    assert not est.on_device_pose(DevicePose(2.0, "map", D)).calibration_changed


def test_the_single_pose_path_is_leaner_than_the_batch_functions():
    """Best-of-repeats timings (robust to a loaded machine); measured here about 8x."""
    import timeit

    rng = np.random.default_rng(0)
    noise = g.GraphNoise.from_config(Config())
    D, X, F = _random_pose(rng), _random_pose(rng, 1.0, 0.1), _random_pose(rng, 0.3, 0.5)
    cov = np.diag(np.full(6, 1e-4))
    plane = np.array([0.0, 0.0, 1.0, 0.0])
    terms, X_inv, mc = g.FloorTerms.of(plane, noise), poses.inverse(X), g.mount_covariance(X, cov, noise)
    fast = min(timeit.repeat(lambda: g.footprint_one(D, F, X_inv, mc, noise, terms, 0.5), number=200, repeat=7))
    batch = min(timeit.repeat(lambda: _batch_footprint(D, F, X, cov, noise, plane, 0.5), number=200, repeat=7))
    assert batch / fast > 3.0, f"fast path {1e6 * fast / 200:.0f} us, batch {1e6 * batch / 200:.0f} us"
