"""A SLAM relocalization jump is detected, nothing spans it, the footprint is right after it.

Two sessions of the same Pepper head sweeps (seed 0):

- ``faults``: the map jumps 0.4 m sideways and 3 deg about up for 1.5 s, then
  returns (``truth/scenario.yaml``'s ``jumps``); inside the excursion every
  device pose equals ``J * map_T_device`` of the clean ``bidir`` session, J
  the map shift;
- a permanent jump built here from ``bidir``: from ``T_JUMP`` on, every device
  pose is ``J * map_T_device`` (the device re-anchored its map for good).

Checked: the jump (and the return) are detected at their stamps; no motion
pair of the calibration (``calibrate.select_pairs``), no hand-eye factor of
the smoothing and none of the daemon's online estimator spans a jump or a
return; after the jump the footprint is right again within a second (in the
device's map as it is then: ``J * truth`` during an excursion and after a
permanent jump, the truth after a return), offline and in the daemon.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from estimator.config import Config
from estimator.core import poses
from estimator.io import messages as msgs
from estimator.io.bags import SessionWriter
from estimator.io.session import read_session
from estimator.sim.metrics import horizontal_errors
from estimator.sim.simulate import load_truth
from estimator.solve import calibrate as cb
from estimator.solve import graph as g
from estimator.solve import smooth as sm
from estimator.solve.online import OnlineEstimator
from estimator.solve.pairs import select_pairs
from estimator.wire import replay as zt
from tests.support.daemon import Client, as_arrays, running_daemon, sim_config

T_JUMP_AFTER = 30.0  # s after the session start: the permanent jump (inside the pitch sweeps)
SETTLE = 1.0  # s: "right again within a second"
# A footprint "right": within a few times what the clean session gives (its max horizontal error is
# ~5 mm, the device's own noise), far below the 0.4 m of the jump.
RIGHT = 0.015  # m


def _device_poses(folder: Path) -> dict[float, np.ndarray]:
    out: dict[float, np.ndarray] = {}
    with AnyReader([folder / "session"], default_typestore=msgs.TYPESTORE) as reader:
        conns = [c for c in reader.connections if c.topic == "/device/pose"]
        for _, _, raw in reader.messages(connections=conns):
            v = msgs.pose_from_msg(msgs.deserialize(raw, msgs.POSE_STAMPED))
            norm = float(np.linalg.norm(v.quat_xyzw))
            if np.all(np.isfinite(v.translation)) and abs(norm - 1.0) < 0.01:  # the faults' bad poses left out
                out.setdefault(round(v.stamp, 6), poses.from_tq(v.translation, v.quat_xyzw / norm))
    return out


@pytest.fixture(scope="module")
def sessions(simulated, tmp_path_factory) -> dict:
    """The faults and bidir sessions (seed 0), the map shift J, and a permanent-jump session built from bidir."""
    faults = simulated("pepper", "faults", 0)
    bidir = simulated("pepper", "bidir", 0)
    (t0, t1), = load_truth(faults).scenario["jumps"]
    clean = _device_poses(bidir)
    jumped = _device_poses(faults)
    inside = [s for s in sorted(jumped) if t0 - 1e-6 <= s <= t1 + 1e-6]
    J = jumped[inside[0]] @ poses.inverse(clean[inside[0]])
    for s in inside:  # the excursion is J applied to the clean poses, exactly
        assert np.allclose(jumped[s] @ poses.inverse(clean[s]), J, atol=1e-9)
    # The permanent jump: bidir with J applied from T_JUMP on (the floor is J-invariant: J turns
    # about the floor normal and shifts along the floor).
    folder = tmp_path_factory.mktemp("permanent_jump")
    for name in ("config.yaml", "robot.urdf"):
        shutil.copy(bidir / name, folder / name)
    shutil.copytree(bidir / "truth", folder / "truth")
    start = float(load_truth(bidir).stamps[0])
    t_jump = min(s for s in clean if s >= start + T_JUMP_AFTER)
    with AnyReader([bidir / "session"], default_typestore=msgs.TYPESTORE) as reader, \
            SessionWriter(folder / "session") as w:
        for conn, t_ns, raw in reader.messages():
            if conn.topic == "/device/pose":
                v = msgs.pose_from_msg(msgs.deserialize(raw, msgs.POSE_STAMPED))
                if v.stamp >= t_jump - 1e-9:
                    t, q = poses.to_tq(J @ poses.from_tq(v.translation, v.quat_xyzw))
                    raw = msgs.encode_pose_stamped(v.stamp, v.frame_id, t, q)
            w.write_raw(conn.topic, conn.msgtype, t_ns * 1e-9, raw)
    n = np.asarray(load_truth(bidir).scenario["floor_coef"])[:3]
    assert np.allclose(J[:3, :3] @ n, n, atol=1e-9)
    return {"faults": faults, "bidir": bidir, "permanent": folder, "J": J, "excursion": (t0, t1), "t_jump": t_jump}


def _errors(folder: Path, stamps: np.ndarray, T: np.ndarray, J: np.ndarray, frame_J: np.ndarray) -> np.ndarray:
    """Horizontal errors against the truth, in the map the device was in at each stamp (frame_J: bool)."""
    truth = load_truth(folder)
    idx = np.searchsorted(truth.stamps, stamps)
    assert np.allclose(truth.stamps[idx], stamps, atol=1e-6)
    want = truth.map_T_footprint[idx].copy()
    want[frame_J] = J @ want[frame_J]
    return horizontal_errors(T, want, np.asarray(truth.scenario["floor_coef"]))


def _mm(e: np.ndarray) -> str:
    return f"{1e3 * e.max():.1f} mm" if len(e) else "-"


def _spans(intervals: list[tuple[float, float]], instant: float) -> list[tuple[float, float]]:
    """The (earlier stamp, later stamp) intervals that hold ``instant`` (a pair across it)."""
    return [(a, b) for a, b in intervals if a < instant - 1e-9 and b >= instant - 1e-9]


@pytest.mark.parametrize("which", ["faults", "permanent"])
def test_offline_the_jump_is_detected_and_nothing_spans_it(sessions, which, monkeypatch):
    folder = sessions[which]
    config = Config.from_yaml(folder / "config.yaml")
    samples = read_session(folder / "session", config)
    jumps = samples.report.stamps("relocalization_jump", "/device/pose")
    returns = samples.report.stamps("relocalization_return", "/device/pose")
    if which == "faults":
        t0, t1 = sessions["excursion"]
        assert jumps == pytest.approx([t0]) and len(returns) == 1 and t1 < returns[0] < t1 + 0.05
        breaks = [t0, returns[0]]
    else:
        assert jumps == pytest.approx([sessions["t_jump"]]) and returns == []
        breaks = [sessions["t_jump"]]
    # Segments split at every break.
    for b in breaks:
        before = samples.segment[samples.stamps < b - 1e-9]
        after = samples.segment[samples.stamps >= b - 1e-9]
        assert before.max() < after.min()

    # The map segments split at every break as well, and only there: one map before, one after (the
    # excursion's poses are dropped; the faults session's gap keeps the map).
    for b in breaks:
        before = samples.map_segment[samples.stamps < b - 1e-9]
        after = samples.map_segment[samples.stamps >= b - 1e-9]
        assert before.max() < after.min()
    assert samples.map_segment[-1] == 1

    # Calibration: no motion pair spans a break.
    pairs = select_pairs(samples, config)
    assert len(pairs.i) > 100
    assert np.all(samples.map_segment[pairs.i] == samples.map_segment[pairs.j])
    intervals = [tuple(sorted((float(samples.stamps[i]), float(samples.stamps[j])))) for i, j in zip(pairs.i, pairs.j)]
    for b in breaks:
        assert not _spans(intervals, b), b

    # Smoothing: no hand-eye factor spans a break (every one is recorded as the graph is built).
    made: list[tuple[float, float]] = []
    original = g.motion_factor

    def recording(key_i, key_j, prev, kf, X_guess, noise):
        made.append((prev.stamp, kf.stamp))
        return original(key_i, key_j, prev, kf, X_guess, noise)

    monkeypatch.setattr(g, "motion_factor", recording)
    calibration = cb.calibrate(samples, config).calibration
    result = sm.smooth(samples, config, calibration)
    assert len(made) > 50
    for b in breaks:
        assert not _spans(made, b), b

    # The footprint is right again within a second of each break (the excursion's poses are dropped
    # offline: they are in a map the session leaves again).
    J = sessions["J"]
    in_J = result.stamps >= breaks[0] - 1e-9 if which == "permanent" else np.zeros(len(result.stamps), bool)
    err = _errors(folder, result.stamps, result.map_T_footprint, J, in_J)
    for b in breaks:
        settled = (result.stamps >= b + SETTLE) & (result.stamps < b + SETTLE + 5.0)
        first = (result.stamps >= b - 1e-9) & (result.stamps < b + SETTLE)
        assert settled.sum() > 100 and err[settled].max() < RIGHT, (b, err[settled].max())
        print(f"\n{which}: offline, break at {b:.3f} s: error in the first second {_mm(err[first])} "
              f"(n={first.sum()}), after it {_mm(err[settled])} max")


@pytest.mark.parametrize("which", ["faults", "permanent"])
def test_daemon_the_jump_is_detected_and_the_footprint_right_after_it(sessions, which, tmp_path, monkeypatch):
    folder = sessions[which]
    config = sim_config(folder)
    calibration = cb.calibrate(read_session(folder / "session", config), config).calibration
    estimator = OnlineEstimator(config, calibration)
    seen: list[tuple[float, float]] = []
    seam = estimator._keyframe_factors

    def recording(key_prev, key, prev, kf, est):  # the estimator's seam for tests
        if prev.segment == kf.segment:
            seen.append((prev.stamp, kf.stamp))
        return seam(key_prev, key, prev, kf, est)

    monkeypatch.setattr(estimator, "_keyframe_factors", recording)
    with running_daemon(config, tmp_path, estimator=estimator, state_file="") as run:
        client = Client(run.endpoint, run.keys)
        try:
            result = zt.replay(folder / "session", run.keys, 8.0, client.session, wait_subscribers=5.0)
            n = result.counts["device/pose"]
            status = client.status_where(lambda s: s["inputs"]["device/pose"]["received"] == n
                                         and s["queue_depth"] == 0 and s["outputs"]["footprint/pose"] > 0, timeout=20)
            answers = client.drain(1.0)
        finally:
            client.close()
    stamps, T = as_arrays(answers)
    order = np.argsort(stamps)
    stamps, T = stamps[order], T[order]
    notes = status["notes"]["device/pose"]
    J = sessions["J"]
    if which == "faults":
        t0, t1 = sessions["excursion"]
        assert notes["relocalization_jump"] == 1 and notes["relocalization_return"] == 1
        back = float(stamps[np.searchsorted(stamps, t1 + 1e-6)])  # the first pose after the excursion
        in_J = (stamps >= t0 - 1e-9) & (stamps < back - 1e-9)
        breaks = [t0, back]
    else:
        assert notes["relocalization_jump"] == 1 and "relocalization_return" not in notes
        in_J = stamps >= sessions["t_jump"] - 1e-9
        breaks = [sessions["t_jump"]]
    # No motion factor of the online estimator spans a break.
    assert len(seen) > 50
    for b in breaks:
        assert not _spans(seen, b), b
    # Right again within a second of each break, in the map the device is in.
    err = _errors(folder, stamps, T, J, in_J)
    for k, b in enumerate(breaks):
        end = breaks[k + 1] if k + 1 < len(breaks) else b + SETTLE + 5.0
        settled = (stamps >= b + SETTLE) & (stamps < end)
        first = (stamps >= b - 1e-9) & (stamps < min(b + SETTLE, end))
        assert settled.sum() > 10 and err[settled].max() < RIGHT, (b, err[settled].max())
        print(f"\n{which}: daemon, break at {b:.3f} s: error in the first second {_mm(err[first])} "
              f"(n={first.sum()}), after it {_mm(err[settled])} max")
    assert status["solver_failures"] == 0 and status["estimator_errors"] == {}
