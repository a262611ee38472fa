"""Bad input, offline and in the daemon: a counted, named rejection, never a crash.

- Every fault of the simulated ``faults`` scenario (Pepper, seed 0: NaN and
  inf positions, a zero and two non-unit quaternions, a duplicate and late
  stamps, an unknown joint, a gap, a relocalization excursion, poses outside
  the joint span): offline (``read_session``, ``slamcal calibrate``'s output)
  and in the daemon (status and log), each under its reason; the calibration
  and footprint errors stay within 1.5x of ``bidir``'s, the same session
  without the faults (same seed, same noise, same true X).
- Payloads no simulation makes: malformed CDR, messages of the wrong type on
  a topic or key, empty joint lists, floor planes with a zero normal, in a
  session file and on the daemon's keys.
- Config and calibration files that are not YAML (or not a mapping): exit
  status 2 with one line naming the file, nothing written.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer

from estimator import cli
from estimator.config import Config
from estimator.io import messages as msgs
from estimator.io.calibfile import read_calibration, write_calibration
from estimator.io.session import read_session
from estimator.sim import evaluate as ev
from estimator.sim.simulate import load_truth
from estimator.solve import calibrate as cb
from estimator.solve import smooth as sm
from estimator.wire import replay as zt
from estimator.wire import zenoh_io as zio
from estimator.wire.run import make_estimator
from tests.support.daemon import Client, as_arrays, running_daemon, sim_config
from tests.support.loaded import truth_errors

RATIO = 1.5
FAULT_REASONS = {  # scenario fault kind -> (reason offline, reason in the daemon, where the daemon counts it)
    "nan_pose": ("nan", "nan", "rejected"),
    "inf_pose": ("nan", "nan", "rejected"),
    "zero_quaternion": ("zero_quaternion", "zero_quaternion", "rejected"),
    "quaternion_near_unit": ("quaternion_normalised", "quaternion_normalised", "notes"),
    "quaternion_far_from_unit": ("quaternion_not_unit", "quaternion_not_unit", "rejected"),
    "duplicate_stamp": ("duplicate_stamp", "duplicate_stamp", "rejected"),
    "out_of_order": ("out_of_order", "out_of_order", "rejected"),
    "unknown_joint": ("unknown_joint", "unknown_joint", "notes"),  # the known joints of the message are kept
    "gap": ("gap", "gap", "notes"),
    "relocalization_jump": ("relocalization_jump", "relocalization_jump", "notes"),
    # Offline a pose outside the joints' span is dropped; the daemon answers at once with the joints
    # it holds (the standing pose before the first joint state: health "degraded").
    "outside_joint_span": ("outside_joint_span", None, None),
}


@pytest.fixture(scope="module")
def pair(simulated) -> dict:
    """The faults and bidir sessions of the same seed, each calibrated and smoothed offline."""
    out = {}
    for name in ("faults", "bidir"):
        folder = simulated("pepper", name, 0)
        config = Config.from_yaml(folder / "config.yaml")
        samples = read_session(folder / "session", config)
        calibration = cb.calibrate(samples, config).calibration
        smoothed = sm.smooth(samples, config, calibration)
        truth = load_truth(folder)
        out[name] = {
            "folder": folder, "config": config, "samples": samples, "calibration": calibration, "truth": truth,
            "cal_error": ev.calibration_errors(calibration, truth.extrinsic),
            "fp_error": truth_errors(folder, smoothed.stamps, smoothed.map_T_footprint),
        }
    assert np.array_equal(out["faults"]["truth"].extrinsic, out["bidir"]["truth"].extrinsic)  # the same X
    return out


def _rms(e: np.ndarray) -> float:
    return float(math.sqrt(np.mean(e**2)))


def test_offline_every_fault_is_counted_and_accuracy_holds(pair, tmp_path, capsys):
    faults, bidir = pair["faults"], pair["bidir"]
    report = faults["samples"].report
    scenario = faults["truth"].scenario
    for kind, (reason, _, _) in FAULT_REASONS.items():
        for topic in {f["topic"] for f in scenario["faults"] if f["kind"] == kind}:
            want = sum(1 for f in scenario["faults"] if f["topic"] == topic and FAULT_REASONS[f["kind"]][0] == reason)
            assert report.count(reason, topic) == want, (kind, topic)
    assert not bidir["samples"].report.counts
    # The faults cost the poses they destroyed and nothing more: each bidir pose missing from the
    # faults samples was rejected, or fell in the gap (never written).
    s_f, s_b = faults["samples"], bidir["samples"]
    rejected = np.array([r.stamp for r in report.rejections if r.topic == "/device/pose"])
    (gap_at,) = report.stamps("gap", "/device/pose")
    gap_end = s_f.stamps[np.searchsorted(s_f.stamps, gap_at, side="right")]
    missing = s_b.stamps[~np.isin(np.round(s_b.stamps, 6), np.round(s_f.stamps, 6))]
    assert len(missing) == len(s_b) - len(s_f)
    for t in missing:
        assert np.min(np.abs(rejected - t)) < 1e-6 or gap_at < t < gap_end, t
    # Calibration keeps one Y = map_T_odom across the gap (the device kept its map) and a new one after
    # the relocalization; every sample left gets its robot-world factor.
    stretches = cb.static_stretches(s_f, faults["config"].calibration.min_rotation)
    assert s_f.segment[-1] == 2 and s_f.map_segment[-1] == 1
    assert stretches.count == 2 and len(stretches.samples) == len(s_f)
    # slamcal calibrate names them too (one line per topic and reason), and finishes.
    assert cli.main(["calibrate", str(faults["folder"] / "session"), "--config", str(faults["folder"] / "config.yaml"),
                     "--out", str(tmp_path / "calib.yaml")]) == 0
    printed = capsys.readouterr().out
    for reason, _, _ in FAULT_REASONS.values():
        assert f": {reason}: " in printed, reason
    # Within 1.5x of the clean session's errors.
    ce_f, ce_b = faults["cal_error"], bidir["cal_error"]
    fe_f, fe_b = faults["fp_error"], bidir["fp_error"]
    print(f"\noffline, faults vs bidir (seed 0): X translation {1e3 * ce_f.translation:.3f} vs "
          f"{1e3 * ce_b.translation:.3f} mm, rotation {1e3 * ce_f.rotation:.3f} vs {1e3 * ce_b.rotation:.3f} mrad; "
          f"footprint RMS {1e3 * _rms(fe_f):.2f} vs {1e3 * _rms(fe_b):.2f} mm, max {1e3 * fe_f.max():.2f} vs "
          f"{1e3 * fe_b.max():.2f} mm")
    assert ce_f.translation <= RATIO * ce_b.translation
    assert ce_f.rotation <= RATIO * ce_b.rotation
    assert _rms(fe_f) <= RATIO * _rms(fe_b)
    assert fe_f.max() <= RATIO * fe_b.max()


def _replay(folder: Path, calibration, tmp_path: Path, caplog) -> tuple[np.ndarray, np.ndarray, dict]:
    config = sim_config(folder)
    estimator = make_estimator("online", config, calibration)
    with running_daemon(config, tmp_path, estimator=estimator, state_file="") as run:
        client = Client(run.endpoint, run.keys)
        try:
            result = zt.replay(folder / "session", run.keys, 10.0, client.session, wait_subscribers=5.0)
            status = client.status_where(
                lambda s: all(s["inputs"][k]["received"] == n for k, n in result.counts.items())
                and s["queue_depth"] == 0, timeout=20)
            answers = client.drain(1.0)
        finally:
            client.close()
    stamps, T = as_arrays(answers)
    return stamps, T, status


def test_daemon_every_fault_is_counted_named_logged_and_accuracy_holds(pair, tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="estimator.wire.daemon")
    faults, bidir = pair["faults"], pair["bidir"]
    s_f, T_f, status = _replay(faults["folder"], faults["calibration"], tmp_path / "f", caplog)
    logged = [r.getMessage() for r in caplog.records if r.name == "estimator.wire.daemon"]
    caplog.clear()
    s_b, T_b, status_b = _replay(bidir["folder"], bidir["calibration"], tmp_path / "b", caplog)
    scenario = faults["truth"].scenario
    keys = {"/device/pose": "device/pose", "/joint_states": "joint_states"}
    for kind, (_, reason, where) in FAULT_REASONS.items():
        if reason is None:
            continue
        for topic in {f["topic"] for f in scenario["faults"] if f["kind"] == kind}:
            key = keys[topic]
            want = sum(1 for f in scenario["faults"] if f["topic"] == topic and FAULT_REASONS[f["kind"]][1] == reason)
            assert status[where].get(key, {}).get(reason) == want, (kind, key, status[where].get(key))
            assert any(f"slamcal/{key}: " in m and f"({reason})" in m for m in logged), (kind, key)
    assert status["notes"]["device/pose"]["relocalization_return"] == 1
    assert set(status["rejected"]) <= {"device/pose", "joint_states"}
    assert status["estimator_errors"] == {} and status_b["rejected"] == {}
    # Every accepted device pose answered; the errors within 1.5x of the clean session's. The
    # excursion is left out: answered in the map the device was in then (test_relocalization).
    assert len(s_f) == status["inputs"]["device/pose"]["accepted"]
    (t0, t1), = scenario["jumps"]
    keep = (s_f < t0 - 1e-9) | (s_f > t1 + 1e-9)
    e_f = truth_errors(faults["folder"], s_f[keep], T_f[keep])
    e_b = truth_errors(bidir["folder"], s_b, T_b)
    print(f"\ndaemon, faults vs bidir (seed 0): footprint RMS {1e3 * _rms(e_f):.2f} vs {1e3 * _rms(e_b):.2f} mm, "
          f"max {1e3 * e_f.max():.2f} vs {1e3 * e_b.max():.2f} mm; rejected {status['rejected']}")
    assert _rms(e_f) <= RATIO * _rms(e_b)
    assert e_f.max() <= RATIO * e_b.max()


# --------------------------------------------------------------------------- payloads no simulation makes


def _bad_session(source: Path, out: Path) -> dict[tuple[str, str], int]:
    """``source`` plus damaged messages; the (topic, reason) counts the reader must give."""
    with AnyReader([source], default_typestore=msgs.TYPESTORE) as reader:
        messages = [(c.topic, c.msgtype, t, bytes(raw)) for c, t, raw in reader.messages()]
    t_mid = messages[len(messages) // 2][2]
    good_pose = msgs.encode_pose_stamped(1.0, "map", np.zeros(3), np.array([0, 0, 0, 1.0]))
    bad = [
        ("/device/pose", msgs.POSE_STAMPED, good_pose[:20]),  # truncated
        ("/device/pose", msgs.POSE_STAMPED, b"\x00\x01\x00\x00" + bytes(7)),
        ("/device/pose", msgs.POSE_STAMPED, b""),
        ("/joint_states", msgs.JOINT_STATE, b"\x00\x01\x00\x00\xff\xff\xff\xff\x00"),  # a huge sequence length
        ("/joint_states", msgs.JOINT_STATE, msgs.encode_joint_state(1.0, [], np.zeros(0))),  # empty
        ("/joint_states", msgs.JOINT_STATE, msgs.encode_joint_state(2.0, [], np.zeros(0))),
        ("/floor", msgs.PLANE, msgs.encode_plane(np.array([0.0, 0.0, 0.0, 1.0]))),  # zero normal
        ("/floor", msgs.PLANE, msgs.encode_plane(np.array([0.0, 0.0, 0.0, 0.0]))),
        ("/floor", msgs.PLANE, b"\x00\x01\x00\x00\x01"),
        ("/device/pose", msgs.PLANE, msgs.encode_plane(np.array([0.0, 1.0, 0.0, 0.0]))),  # wrong type
        ("/device/pose", msgs.PLANE, msgs.encode_plane(np.array([0.0, 1.0, 0.0, 0.0]))),
        ("/joint_states", msgs.POSE_STAMPED, good_pose),
    ]
    with Writer(out, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns: dict[tuple[str, str], object] = {}
        items = messages + [(topic, typ, t_mid + 1_000_000 * (k + 1), raw) for k, (topic, typ, raw) in enumerate(bad)]
        for topic, typ, t, raw in sorted(items, key=lambda m: m[2]):
            if (topic, typ) not in conns:
                conns[(topic, typ)] = w.add_connection(topic, typ, typestore=msgs.TYPESTORE)
            w.write(conns[(topic, typ)], t, raw)
    return {("/device/pose", "malformed"): 3, ("/joint_states", "malformed"): 1,
            ("/joint_states", "empty_joint_state"): 2, ("/floor", "zero_normal"): 2, ("/floor", "malformed"): 1,
            ("/device/pose", "wrong_type"): 2, ("/joint_states", "wrong_type"): 1}


def test_offline_malformed_wrong_type_empty_and_zero_normal_are_counted(pair, tmp_path, capsys):
    bidir = pair["bidir"]
    session = tmp_path / "bad_session"
    expected = _bad_session(bidir["folder"] / "session", session)
    config = bidir["config"]
    samples = read_session(session, config)
    for (topic, reason), n in expected.items():
        assert samples.report.count(reason, topic) == n, (topic, reason, samples.report.as_dict())
    assert sum(samples.report.counts.values()) == sum(expected.values())  # nothing else rejected
    assert len(samples) == len(bidir["samples"])  # every good message kept
    assert cli.main(["calibrate", str(session), "--config", str(bidir["folder"] / "config.yaml"),
                     "--out", str(tmp_path / "calib.yaml")]) == 0
    printed = capsys.readouterr().out
    for topic, reason in expected:
        assert f"{topic}: {reason}: " in printed
    error = ev.calibration_errors(read_calibration(tmp_path / "calib.yaml"), bidir["truth"].extrinsic)
    assert error.translation <= RATIO * bidir["cal_error"].translation + 1e-6
    assert error.rotation <= RATIO * bidir["cal_error"].rotation + 1e-6


def test_daemon_malformed_wrong_type_empty_and_zero_normal_are_counted(rover_config, tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="estimator.wire.daemon")
    cases = [  # (key, payload, encoding type or a Zenoh encoding, reason)
        (zio.DEVICE_POSE, b"\x00\x01\x00\x00\x00", None, "decode_error"),
        (zio.DEVICE_POSE, b"", None, "decode_error"),
        (zio.DEVICE_POSE, msgs.encode_plane(np.array([0, 1.0, 0, 0])), msgs.PLANE, "wrong_type"),
        (zio.DEVICE_POSE, msgs.encode_plane(np.array([0, 1.0, 0, 0])), None, "decode_error"),  # CDR of another type
        (zio.DEVICE_POSE, b"pose", zio.zenoh.Encoding.TEXT_PLAIN, "wrong_type"),
        (zio.JOINT_STATES, msgs.encode_joint_state(3.0, [], np.zeros(0)), None, "empty_joint_state"),
        (zio.JOINT_STATES, b"\x00\x01\x00\x00\xff\xff\xff\xff", None, "decode_error"),
        (zio.JOINT_STATES, msgs.encode_pose_stamped(3.0, "map", np.zeros(3), np.array([0, 0, 0, 1.0])),
         msgs.POSE_STAMPED, "wrong_type"),
        (zio.ODOM, msgs.encode_joint_state(3.0, ["pan"], np.zeros(1)), msgs.JOINT_STATE, "wrong_type"),
        (zio.ODOM, b"\x00\x01\x00\x00" + bytes(3), None, "decode_error"),
        (zio.FLOOR, msgs.encode_plane(np.array([0.0, 0.0, 0.0, 1.0])), None, "zero_normal"),
        (zio.FLOOR, msgs.encode_plane(np.array([1e-12, 0.0, 0.0, 1.0])), None, "zero_normal"),
        (zio.FLOOR, msgs.encode_plane(np.array([np.nan, 0.0, 1.0, 1.0])), None, "nan"),
        (zio.FLOOR, b"\x00\x01\x00\x00\x01\x02", None, "decode_error"),
    ]
    with running_daemon(rover_config, tmp_path, state_file="") as run:
        client = Client(run.endpoint, run.keys)
        try:
            for i, (key, payload, enc, _) in enumerate(cases):
                if isinstance(enc, str):
                    client.put(key, payload, typename=enc)
                elif enc is not None:
                    client.put(key, payload, encoding=enc)
                else:
                    client.put(key, payload)
                # after each, a good pose is answered at once
                stamp = 10.0 + i
                client.pose(stamp, [1.0, 0.0, 1.0], [0, 0, 0, 1])
                assert abs(client.footprint().stamp - stamp) < 1e-9
            status = client.status_where(lambda s: s["outputs"].get("footprint/pose", 0) == len(cases)
                                         and sum(v["received"] for v in s["inputs"].values()) == 2 * len(cases))
        finally:
            client.close()
    logged = [r.getMessage() for r in caplog.records if r.name == "estimator.wire.daemon"]
    want: dict[tuple[str, str], int] = {}
    for key, _, _, reason in cases:
        want[(key, reason)] = want.get((key, reason), 0) + 1
    got = {(k, r): n for k, reasons in status["rejected"].items() for r, n in reasons.items()}
    assert got == want
    for key, reason in want:
        assert any(m.startswith(f"slamcal/{key}: rejected ({reason})") for m in logged), (key, reason)
    for key in zio.INPUT_KEYS:
        counts = status["inputs"][key]
        assert counts["accepted"] + counts["rejected"] == counts["received"]
    assert status["estimator_errors"] == {}


NOT_YAML = {
    "binary": b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe",
    "unterminated": b"robot: {urdf: [robot.urdf\n",
    "tabs": b"robot:\n\turdf: robot.urdf\n",
    "a_list": b"- robot\n- urdf\n",
    "a_scalar": b"just words\n",
}


@pytest.mark.parametrize("what", sorted(NOT_YAML))
def test_config_and_calibration_files_that_are_not_yaml(pair, tmp_path, capsys, what):
    bidir = pair["bidir"]
    bad = tmp_path / f"{what}.yaml"
    bad.write_bytes(NOT_YAML[what])
    good_config = str(bidir["folder"] / "config.yaml")
    calib = write_calibration(bidir["calibration"], tmp_path / "calib.yaml")
    session = str(bidir["folder"] / "session")
    runs = [
        ("calibrate", [session, "--config", str(bad), "--out", str(tmp_path / "out.yaml")], tmp_path / "out.yaml"),
        ("smooth", [session, "--config", str(bad), "--calibration", str(calib), "--out", str(tmp_path / "t.tum")],
         tmp_path / "t.tum"),
        ("smooth", [session, "--config", good_config, "--calibration", str(bad), "--out", str(tmp_path / "t.tum")],
         tmp_path / "t.tum"),
        ("run", ["--config", str(bad), "--listen", "tcp/127.0.0.1:0"], None),
        ("run", ["--config", good_config, "--calibration", str(bad), "--listen", "tcp/127.0.0.1:0"], None),
        ("replay", [session, "--config", str(bad)], None),
        ("record", ["--out", str(tmp_path / "rec"), "--config", str(bad)], tmp_path / "rec"),
    ]
    for command, argv, output in runs:
        status = cli.main([command, *argv])
        err = capsys.readouterr().err.strip().splitlines()
        assert status == 2, (command, argv, err)
        assert len(err) == 1 and err[0].startswith(f"slamcal {command}: error: ") and str(bad) in err[0], err
        assert "Traceback" not in err[0]
        assert output is None or not output.exists(), (command, output)


def test_config_floor_with_a_zero_normal_is_a_config_error(pair, tmp_path, capsys):
    bidir = pair["bidir"]
    data = yaml.safe_load((bidir["folder"] / "config.yaml").read_text())
    data["robot"]["urdf"] = str(bidir["folder"] / "robot.urdf")
    data["floor"] = {"normal": [0.0, 0.0, 0.0], "offset": 0.0}
    bad = tmp_path / "zero_floor.yaml"
    bad.write_text(yaml.safe_dump(data))
    status = cli.main(["calibrate", str(bidir["folder"] / "session"), "--config", str(bad),
                       "--out", str(tmp_path / "out.yaml")])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and "floor.normal" in err[0] and str(bad) in err[0], err
    assert not (tmp_path / "out.yaml").exists()


@pytest.mark.parametrize("make, reason", [
    (lambda: msgs.PoseValue(5.0, "map", np.array([1e300, 0.0, 0.0]), np.array([0, 0, 0, 1.0])), "out_of_range"),
    (lambda: msgs.PoseValue(5.0, "map", np.array([0.0, -2e7, 0.0]), np.array([0, 0, 0, 1.0])), "out_of_range"),
    (lambda: msgs.PoseValue(5.0, "map", np.zeros(3), np.array([1e200, 0, 0, 1.0])), "quaternion_not_unit"),
    (lambda: msgs.PoseValue(5.0, "map", np.zeros(3), np.array([1e-200, 0, 0, 0])), "zero_quaternion"),
])
def test_finite_values_no_robot_means_are_rejected(make, reason):
    """Huge but finite numbers (a flipped exponent bit) would overflow the products downstream."""
    from estimator.config import ValidationConfig
    from estimator.core.samples import InputReport
    from estimator.io import validate

    report = InputReport()
    assert validate.check_pose(make(), "/device/pose", report, ValidationConfig()) is None
    assert report.count(reason) == 1
    joints = msgs.JointValue(5.0, ("HeadYaw", "HeadPitch"), np.array([0.1, 1e12]))
    kept = validate.check_joints(joints, "/joint_states", report, ValidationConfig(), {"HeadYaw", "HeadPitch"})
    assert kept is not None and kept.names == ("HeadYaw",) and report.count("out_of_range", "/joint_states") == 1
    plane = msgs.PlaneValue(np.array([0.0, 1.0, 0.0, 3e7]))
    assert validate.check_plane(plane, "/floor", report, ValidationConfig(), 5.0) is None
    assert report.count("out_of_range", "/floor") == 1
