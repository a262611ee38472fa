"""Online: the daemon's clock offset and joint latency as slowly varying estimates.

Real parts: simulated sessions (the shipped Pepper URDF and the rover), read
from their bag files, fed to the online estimator (real GTSAM, real
Pinocchio) in arrival order (``tests.support.online_feed``), or replayed over real
Zenoh into the daemon. The simulator's clock: robot stamps = true time +
clock_offset + clock_drift * (true time since the start); so the true
``time_offset`` (device minus robot) at device time t is
``-(clock_offset + clock_drift * (t - start))``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import queue
from pathlib import Path

import numpy as np
import pytest

from estimator.config import Config
from estimator.core import poses
from estimator.core.calibration import Calibration
from estimator.core.events import Event
from estimator.core.interface import JointSample
from estimator.core.kinematics import RobotModel
from estimator.io import messages as msgs
from estimator.io.calibfile import read_calibration
from estimator.sim.simulate import load_truth
from estimator.solve.online import OnlineEstimator
from estimator.solve.passthrough import JOINTS_STOPPED, PassThroughEstimator
from estimator.timing.online import STEP_RUN, Measurement, OnlineTiming
from estimator.wire import replay as zt
from estimator.wire import zenoh_io as zio
from estimator.wire.run import make_estimator
from tests.support.daemon import NO_SCOUTING, RawClient, running_daemon
from tests.support.online_feed import feed_session
from tests.support.paths import ROOT

START = 100.0  # SimOptions.start: the first device stamp


def _config(folder: Path, **time_changes) -> Config:
    config = Config.from_yaml(folder / "config.yaml")
    return dataclasses.replace(config, zenoh=NO_SCOUTING, time=dataclasses.replace(config.time, **time_changes))


def _with_timing(cal: Calibration, offset: float | None, latency: float | None, std: float = 0.001) -> Calibration:
    """The calibration with calib.yaml's timing keys (None: none written, as an old calib.yaml)."""
    extra = {k: v for k, v in cal.extra.items() if not k.startswith(("time_", "joint_latency"))}
    if offset is not None:
        extra.update(time_offset=offset, time_offset_std=std, joint_latency=latency, joint_latency_std=std)
    return dataclasses.replace(cal, extra=extra)


@pytest.mark.slow
@pytest.mark.parametrize("robot", ["rover", "pepper"])
def test_a_drifting_clock_is_tracked(simulated, robot) -> None:
    """100 ppm over 4 min moves the offset by 24 ms: the estimate follows it to ~1 ms, skew and all."""
    drift, offset0 = 1e-4, 0.3
    folder = simulated(robot, "drift", 1, duration=240.0, clock_offset=offset0, clock_drift=drift)
    truth = load_truth(folder)
    cal = _with_timing(read_calibration(folder / "truth" / "extrinsic.yaml"), -offset0, 0.0)
    fed = feed_session(folder, _config(folder), cal)
    clock = fed.estimator.clock
    t_end = float(fed.stamps[-1])
    true_end = -(offset0 + drift * (t_end - START))
    assert abs(true_end + offset0) > 0.02  # the clock really drifted (24 ms)
    # The offset in use at the last pose (the estimate carried forward by its skew) against the truth.
    at_end = fed.estimator.shifts.odom_at(t_end)
    print(f"\n{robot}: offset at the end {at_end:.5f} s, truth {true_end:.5f} s "
          f"(error {1e3 * abs(at_end - true_end):.2f} ms), skew {1e6 * clock.skew:.1f} ppm")
    # The offset at the end within 2 ms (its std ~0.6 ms); the skew recovered.
    assert at_end == pytest.approx(true_end, abs=2e-3)
    assert clock.skew == pytest.approx(-drift, abs=2e-5)
    assert abs(fed.estimator.joint_latency) < 2e-3  # the joints do not lag here
    # Every refinement after the first minute within 3 ms of the truth of its time, none rejected.
    late = [(t, o) for t, o, *_ in fed.trace if t > START + 60.0]
    assert len(late) >= 15
    assert max(abs(o + offset0 + drift * (t - START)) for t, o in late) < 3e-3
    assert clock.outliers == 0 and clock.steps == 0
    assert fed.estimator.health()["timing"]["source"] == "online"
    assert len(fed.stamps) == len(truth.stamps)


def test_the_joint_latency_is_found_online_from_a_calibration_without_timing(simulated) -> None:
    """swing: joints lag 0.15 s; calib.yaml has no timing. Latency, not offset, takes the joint shift."""
    folder = simulated("pepper", "swing", 0)
    cal = _with_timing(read_calibration(folder / "calibration_supplied.yaml"), None, None)
    fed = feed_session(folder, _config(folder), cal)
    est = fed.estimator
    h = est.health()["timing"]
    assert h["searches"] == 1  # no guess: searched first
    assert h["joint_shift_s"] == pytest.approx(-0.15, abs=1e-3)
    assert h["joint_shift_std_s"] < 1e-3
    assert est.joint_latency == pytest.approx(0.15, abs=2e-3)
    assert abs(est.time_offset) < 2e-3
    assert est.shifts.joints == pytest.approx(-0.15, abs=1e-3)


def test_an_unknown_clock_offset_is_searched_online(simulated) -> None:
    """rover, robot clock 2 s ahead, calib.yaml without timing: found on the first window that turns."""
    folder = simulated("rover", "rover", 2, clock_offset=2.0)
    cal = _with_timing(read_calibration(folder / "truth" / "extrinsic.yaml"), None, None)
    fed = feed_session(folder, _config(folder), cal)
    est = fed.estimator
    assert est.clock.searches == 1
    assert est.time_offset == pytest.approx(-2.0, abs=2e-3)
    assert abs(est.joint_latency) < 5e-3
    # With the offset found, the footprint is right after the first window.
    err = fed.horizontal_errors(folder)
    late = fed.stamps > fed.stamps[0] + 2 * est.clock.window
    assert np.median(err[late]) < 0.01, np.median(err[late])


def test_online_timing_can_be_turned_off(simulated) -> None:
    folder = simulated("pepper", "swing", 0)
    cal = _with_timing(read_calibration(folder / "calibration_supplied.yaml"), 0.0, 0.1)
    fed = feed_session(folder, _config(folder, online=False), cal)
    assert fed.trace == []
    assert fed.estimator.joint_latency == 0.1
    assert fed.estimator.health()["timing"]["source"] == "calibration"


# ---------------------------------------------------------------------------- the filter alone


def _timing(offset_std: float | None = 0.001) -> OnlineTiming:
    config = Config.from_yaml(ROOT / "config" / "robots" / "pepper.yaml")
    return OnlineTiming(config.time, RobotModel(config.robot), 0.0, 0.0, offset_std, offset_std, "calibration")


def _odom_measurement(stamp: float, z: float, std: float = 0.001) -> Measurement:
    return Measurement(stamp, np.array([z]), np.array([[1.0, 0.0, 0.0]]), np.array([[std**2]]), 0.001, "odom")


def test_a_stray_refinement_is_left_out_and_a_clock_step_is_followed() -> None:
    t = _timing()
    t._predict(0.0)
    assert t._fuse(_odom_measurement(0.0, 0.0005))
    assert t.offset == pytest.approx(0.0005 / 2, abs=1e-4)
    # One refinement 0.4 s off: gated out, nothing changes.
    before = t.offset
    assert not t._fuse(_odom_measurement(10.0, 0.4))
    assert t.outliers == 1 and t.offset == before
    # A step: STEP_RUN refinements in a row agree on +0.4 s: the estimate restarts there.
    for k in range(1, STEP_RUN):
        t._predict(10.0 * (k + 1))
        changed = t._fuse(_odom_measurement(10.0 * (k + 1), 0.4 + 1e-4 * k))
    assert changed and t.steps == 1
    assert t.offset == pytest.approx(0.4, abs=1e-3)
    assert t.stds()[0] < 0.002
    # Three stray refinements that disagree with each other are no step.
    t2 = _timing()
    for k, z in enumerate((0.4, -0.3, 0.9)):
        t2._predict(10.0 * k)
        t2._fuse(_odom_measurement(10.0 * k, z))
    assert t2.steps == 0 and abs(t2.offset) < 1e-3


def test_no_rotation_tells_nothing() -> None:
    t = _timing()
    R = np.eye(3)
    for k in range(900):  # 30 s of a still device and still joints
        t.add_device(START + k / 30, R)
        t.add_joints(START + k / 30, {})
        t.add_odom(START + k / 30, R)
    t.due()
    assert t.update() is False
    assert t.no_motion == 1 and t.updates == 0


def test_the_timing_survives_a_restart(simulated) -> None:
    folder = simulated("pepper", "swing", 0)
    config = _config(folder)
    cal = _with_timing(read_calibration(folder / "calibration_supplied.yaml"), None, None)
    fed = feed_session(folder, config, cal)
    state = fed.estimator.state()
    # Restarted without a calib.yaml's timing: the saved estimate resumes.
    again = OnlineEstimator(config, cal, background=False)
    again.restore(state)
    assert again.shifts == fed.estimator.shifts
    assert again.health()["timing"]["source"].startswith("state")
    # A calib.yaml with timing given now wins over the saved one.
    given = OnlineEstimator(config, _with_timing(cal, 0.0, 0.05), background=False)
    given.restore(state)
    assert given.joint_latency == 0.05


# ---------------------------------------------------------------------------- through the daemon


def test_the_daemon_holds_poses_back_for_late_joints_and_publishes_its_timing(simulated, tmp_path) -> None:
    """The swing session over Zenoh with daemon.hold_back: each pose waits for the joints of its corrected time.

    The timing shows in status and rides on /calibration as its attachment.
    """
    folder = simulated("pepper", "swing", 0)
    base = _config(folder)
    cal = _with_timing(read_calibration(folder / "calibration_supplied.yaml"), 0.0, 0.15, std=0.002)
    truth = load_truth(folder)
    results = {}
    for hold in (0.0, 0.4):
        config = dataclasses.replace(base, daemon=dataclasses.replace(base.daemon, hold_back=hold))
        estimator = make_estimator("online", config, cal)
        with running_daemon(config, tmp_path / f"h{hold}", estimator=estimator) as (endpoint, keys, _):
            client = RawClient(endpoint, keys)
            attachments: queue.SimpleQueue = queue.SimpleQueue()
            # Bound, not looked up: a late sample of this round must not land in the next round's queue.
            sub = client.session.declare_subscriber(
                keys.calibration,
                lambda s, attachments=attachments: attachments.put(
                    None if s.attachment is None else json.loads(s.attachment.to_bytes())),
            )
            try:
                result = zt.replay(folder / "session", keys, 4.0, client.session, wait_subscribers=5.0)
                answers = [client.footprint(timeout=10.0)[1] for _ in range(result.counts["device/pose"])]
                status = client.status_where(lambda s: s["outputs"].get("footprint/pose", 0) >= len(answers))
            finally:
                zio.close_quietly(sub)
                client.close()
        stamps = np.array([msgs.seconds_of(a.header.stamp) for a in answers])
        values = [msgs.pose_from_msg(a) for a in answers]
        T = poses.from_tq(np.array([v.translation for v in values]), np.array([v.quat_xyzw for v in values]))
        idx = np.searchsorted(truth.stamps, stamps)
        from estimator.sim.metrics import horizontal_errors

        err = horizontal_errors(T, truth.map_T_footprint[idx], np.asarray(truth.scenario["floor_coef"]))
        results[hold] = (stamps, err, status, attachments)
    s0, e0, _, _ = results[0.0]
    s1, e1, status, attachments = results[0.4]
    assert len(s1) == len(truth.stamps) and np.all(np.diff(s1) > 0)  # every pose, in order
    hb = status["hold_back"]
    # Joints 0.15 s late: nearly every pose waits for them, and they come within the hold-back.
    assert hb["held"] == 0 and hb["waited"] + hb["expired"] <= len(s1)
    assert hb["waited"] > 0.9 * len(s1) and hb["expired"] < 0.02 * len(s1), hb
    # The joints of the corrected time: the footprint error falls (held joints lag 0.15 s of a 1 Hz swing).
    rms0, rms1 = math.sqrt(np.mean(e0**2)), math.sqrt(np.mean(e1**2))
    print(f"\nswing over Zenoh: footprint RMS {1e3 * rms0:.1f} mm answering at once, {1e3 * rms1:.1f} mm held back; "
          f"max {1e3 * e0.max():.1f} vs {1e3 * e1.max():.1f} mm")
    assert rms1 < 0.7 * rms0, (rms0, rms1)
    assert e1.max() < 0.02, e1.max()  # the daemon's bound on swing is 3 cm; with hold-back it does better
    # The timing in status and on /calibration.
    timing = status["calibration"]["timing"]
    assert timing["joint_latency_s"] == pytest.approx(0.15, abs=2e-3)
    assert status["health"]["timing"]["updates"] >= 1
    seen = []
    while not attachments.empty():
        seen.append(attachments.get())
    assert seen and all(a is not None for a in seen)
    assert seen[-1]["joint_latency_s"] == pytest.approx(0.15, abs=2e-3)
    assert {"time_offset_s", "time_offset_std_s", "joint_latency_std_s", "source"} <= set(seen[-1])


def test_bad_timing_settings_are_one_line_errors(simulated, tmp_path, capsys) -> None:
    import yaml

    from estimator import cli

    folder = simulated("pepper", "swing", 0)
    data = yaml.safe_load((folder / "config.yaml").read_text())
    data["robot"]["urdf"] = str((folder / data["robot"]["urdf"]).resolve()) if not Path(
        data["robot"]["urdf"]).is_absolute() else data["robot"]["urdf"]
    good = tmp_path / "good.yaml"
    good.write_text(yaml.safe_dump(data))
    data["time"] = {"online_window": 0.0}
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(data))
    for argv, needle in (
        (["run", "--config", str(good), "--hold-back", "-1", "--listen", "tcp/127.0.0.1:0"], "--hold-back"),
        (["run", "--config", str(bad), "--listen", "tcp/127.0.0.1:0"], "time.online_window"),
    ):
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0] and "Traceback" not in err[0], err


def test_refinements_go_on_after_the_clocks_restart(simulated) -> None:
    """The session replayed again into the same estimator.

    Its first messages are marked clock_reset, as the daemon does.
    """
    folder = simulated("pepper", "swing", 0)
    config = _config(folder)
    cal = _with_timing(read_calibration(folder / "calibration_supplied.yaml"), 0.0, 0.15, std=0.002)
    fed = feed_session(folder, config, cal)
    est = fed.estimator
    first = est.clock.updates
    assert first >= 2
    again = feed_session(folder, config, cal, estimator=est, first_event=Event.CLOCK_RESET)
    assert est.clock.searches == 1  # a robot clock that reset is searched again, without a guess
    assert est.clock.updates >= 2 * first - 1
    assert again.estimator.joint_latency == pytest.approx(0.15, abs=2e-3)


def test_hold_back_does_not_wait_for_joints_that_do_not_come(simulated) -> None:
    import time

    folder = simulated("pepper", "swing", 0)
    config = _config(folder)
    cal = read_calibration(folder / "calibration_supplied.yaml")
    est = PassThroughEstimator(config, cal)
    assert est.covered(150.0)  # no joint state ever: nothing to wait for
    est.on_joints(JointSample(100.0, ("HeadPitch",), np.array([0.1])))
    assert est.covered(99.9) and not est.covered(100.1)  # they flow: wait for the one of 100.1 s
    est._last_joint_arrival = time.monotonic() - 2 * JOINTS_STOPPED  # then they stopped
    assert est.covered(100.1)
