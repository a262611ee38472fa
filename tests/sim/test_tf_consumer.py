"""The TF consumer harness (tests.support.tf_consumer) against streams whose answers are known.

Hand-made TF and odometry messages, published by the test over Zenoh on
loopback, and the truth of a simulated navigate session replayed as a
perfect localizer would publish it: the harness must find what tf2 finds
(interpolation, extrapolation into the future and the past), and its
comparisons must give back the errors put in.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import zenoh

from estimator.wire import zenoh_io as zio
from tests.support import tf_consumer as tc
from tests.support.daemon import NO_SCOUTING
from tests.support.tf_consumer import FUTURE, OK, PAST, planar_matrix

S = 1_000_000_000  # ns per s


@pytest.fixture
def zenoh_pair():
    """Two peer sessions on loopback: (publisher side, consumer side)."""
    endpoint = f"tcp/127.0.0.1:{zio.free_port()}"
    pub = zio.open_session(NO_SCOUTING, listen=[endpoint])
    sub = zio.open_session(NO_SCOUTING, connect=[endpoint])
    try:
        yield pub, sub
    finally:
        zio.close_quietly(sub, pub)


def publishers(session: zenoh.Session, prefix: str, *names: str) -> dict[str, zenoh.Publisher]:
    return {n: session.declare_publisher(f"{prefix}/{n}", reliability=zenoh.Reliability.RELIABLE,
                                         congestion_control=zenoh.CongestionControl.BLOCK) for n in names}


def wait_matched(pubs: dict[str, zenoh.Publisher], timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not all(p.matching_status.matching for p in pubs.values()):
        assert time.monotonic() < deadline, "the consumer's subscribers never matched"
        time.sleep(0.01)


def wait_for(condition, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "the consumer never got there"
        time.sleep(0.005)


# ----------------------------------------------------------------------------- tf2's lookup


def test_buffer_interpolates_between_neighbours_and_refuses_to_extrapolate():
    buf = tc.TransformBuffer(cache_time=10.0)
    assert buf.lookup(5 * S) == (None, PAST)  # nothing yet
    buf.insert(10 * S, planar_matrix(1.0, 2.0, 0.0))
    T, status = buf.lookup(10 * S)
    assert status == OK and T[0, 3] == 1.0  # one transform: only its own stamp
    assert buf.lookup(10 * S + 1)[1] == FUTURE and buf.lookup(10 * S - 1)[1] == PAST
    buf.insert(11 * S, planar_matrix(3.0, 2.0, math.pi / 2))
    T, status = buf.lookup(10 * S + S // 4)
    assert status == OK
    np.testing.assert_allclose(tc.planar(T), (1.5, 2.0, math.pi / 8), atol=1e-12)  # lerp and slerp
    assert buf.lookup(11 * S)[1] == OK and buf.lookup(11 * S + 1)[1] == FUTURE
    # An older transform arriving late goes in its place; the cache keeps 10 s behind the newest.
    buf.insert(9 * S, planar_matrix(0.0, 0.0, 0.0))
    assert buf.stamps == [9 * S, 10 * S, 11 * S]
    buf.insert(20 * S, planar_matrix(0.0, 0.0, 0.0))
    assert buf.stamps == [10 * S, 11 * S, 20 * S]
    assert buf.lookup(9 * S + S // 2)[1] == PAST


def test_consumer_over_zenoh_finds_what_tf2_finds_and_counts_extrapolations(zenoh_pair):
    pub_session, sub_session = zenoh_pair
    consumer = tc.TfConsumer(sub_session, "robots/r1")
    pubs = publishers(pub_session, "robots/r1", "tf", "odom")
    wait_matched(pubs)
    odom_at_one = planar_matrix(1.0, 0.0, 0.0)  # the footprint 1 m ahead in odom

    def tf(*transforms):
        n = len(consumer.snapshot()[1])
        pubs["tf"].put(tc.encode_tf(transforms))
        wait_for(lambda: len(consumer.snapshot()[1]) == n + len(transforms))

    def odom(stamp, T=odom_at_one, frame_id="odom"):
        n = len(consumer.lookups)
        pubs["odom"].put(tc.encode_odometry(stamp, frame_id, "base_footprint", T))
        assert consumer.wait(n + 1)
        return consumer.lookups[-1]

    before = odom(9 * S)
    assert (before.status, before.map_T_footprint, before.newest_tf) == (PAST, None, None)  # no transform yet
    # map -> odom at 10 s and 11 s, the first with the odometry's own child in the same message and slashed names.
    tf((10 * S, "/map", "/odom", planar_matrix(1.0, 2.0, 0.0)),
       (10 * S, "odom", "base_footprint", planar_matrix(5.0, 5.0, 1.0)))
    tf((11 * S, "map", "odom", planar_matrix(3.0, 2.0, math.pi / 2)))

    mid = odom(10 * S + S // 2)
    assert mid.status == OK and mid.newest_tf == 11 * S
    c = math.cos(math.pi / 4)
    np.testing.assert_allclose(tc.planar(mid.map_T_footprint), (2.0 + c, 2.0 + c, math.pi / 4), atol=1e-9)
    exact = odom(11 * S)
    np.testing.assert_allclose(tc.planar(exact.map_T_footprint), (3.0, 3.0, math.pi / 2), atol=1e-9)

    late = odom(11 * S + S // 5)  # later than every map -> odom: an extrapolation into the future
    assert late.status == FUTURE and late.map_T_footprint is None
    assert odom(9 * S).status == PAST
    assert odom(10 * S + S // 2, frame_id="other_odom").status == PAST  # no map -> other_odom at all

    # A post-dated transform (as a localizer stamps it) makes the same lookup succeed.
    tf((12 * S, "map", "odom", planar_matrix(3.0, 2.0, math.pi / 2)))
    again = odom(11 * S + S // 5)
    assert again.status == OK
    np.testing.assert_allclose(tc.planar(again.map_T_footprint), (3.0, 3.0, math.pi / 2), atol=1e-9)

    # A payload that is no TFMessage is recorded, and the consumer goes on.
    pubs["tf"].put(b"\x00\x01\x00\x00garbage")
    wait_for(lambda: len(consumer.errors) == 1)
    assert odom(11 * S).status == OK

    counts = consumer.extrapolations()
    assert counts == {"lookups": 8, FUTURE: 1, PAST: 3}
    assert consumer.extrapolations(10 * S, 12 * S) == {"lookups": 6, FUTURE: 1, PAST: 1}
    assert [x.stamp for x in consumer.transforms("map", "odom")] == [10 * S, 11 * S, 12 * S]
    assert len(consumer.transforms("odom", "base_footprint")) == 1
    assert len(consumer.footprints()) == 4
    consumer.close()


# ----------------------------------------------------------------------------- against a navigate session's truth


def replay_localizer(pub_session, consumer, folder, map_odom_of, prefix: str) -> None:
    """Publish ``map -> odom`` at each odometry stamp of the session, then, once all arrived, its /odom.

    (Zenoh keeps order per key, not across keys: transforms first, so that no
    lookup depends on which subscriber's callback ran first; the consumer keeps
    the whole session in its cache.)
    """
    from rosbags.highlevel import AnyReader

    with AnyReader([folder / "session"]) as reader:
        conns = [c for c in reader.connections if c.topic == "/odom"]
        odom = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(connections=conns)]
    stamps = [tc.stamp_ns(m.header.stamp) for m in odom]
    pubs = publishers(pub_session, prefix, "tf", "odom")
    wait_matched(pubs)
    n_tf, n0 = len(consumer.snapshot()[1]), len(consumer.lookups)
    for i, s in enumerate(stamps):
        pubs["tf"].put(tc.encode_tf([(s, "map", "odom", map_odom_of(i, s))]))
    wait_for(lambda: len(consumer.snapshot()[1]) == n_tf + len(stamps), timeout=30.0)
    for s, m in zip(stamps, odom):
        T = tc.matrix(m.pose.pose.position, m.pose.pose.orientation)
        pubs["odom"].put(tc.encode_odometry(s, m.header.frame_id, m.child_frame_id, T))
    assert consumer.wait(n0 + len(odom), timeout=30.0)
    for p in pubs.values():
        p.undeclare()


@pytest.fixture
def navigate_session(simulated):
    # A robot clock 0.3 s ahead of the device's: the truth must be looked up through it.
    return simulated("rover", "navigate", 8, duration=40.0, clock_offset=0.3)


def test_the_true_map_to_odom_gives_no_error_and_an_offset_gives_its_size(zenoh_pair, navigate_session):
    pub_session, sub_session = zenoh_pair
    truth = tc.load_truth(navigate_session)
    assert truth.robot_ns(truth.stamps[0]) - truth.stamps[0] == 3 * S // 10  # the robot clock runs 0.3 s ahead
    intervals = truth.intervals()
    for name, shift, turn, expect_xy, expect_yaw in (("exact", 0.0, 0.0, 0.0, 0.0),
                                                     ("shifted", 0.05, 0.0, 0.05, 0.0),
                                                     ("turned", 0.0, math.radians(1.0), None, 1.0)):
        consumer = tc.TfConsumer(sub_session, f"t/{name}", cache_time=1000.0)
        # map' = D * map: every footprint moves by D in the navigation map.
        D = planar_matrix(shift, 0.0, turn)
        replay_localizer(pub_session, consumer, navigate_session,
                         lambda i, _s, D=D: D @ truth.map_T_odom[i], f"t/{name}")
        assert consumer.extrapolations() == {"lookups": len(truth.odom_stamps), FUTURE: 0, PAST: 0}
        errors = tc.footprint_errors(consumer.footprints(), truth, intervals)
        whole = errors["whole"]
        assert whole.n > 0.95 * 40 * 50  # 50 Hz odometry over the session (the margins outside the truth left out)
        if expect_xy is not None:
            assert abs(whole.rms - expect_xy) < 2e-4 and abs(whole.max - expect_xy) < 5e-4, str(whole)
        else:  # a 1 deg turn about the map origin: the error is the footprint's distance from it times 1 deg
            r = np.hypot(truth.x, truth.y)
            assert r.min() * math.radians(1) - 1e-3 < whole.rms < r.max() * math.radians(1) + 1e-3
        assert abs(whole.yaw_rms - expect_yaw) < 0.01 and abs(whole.yaw_max - expect_yaw) < 0.02, str(whole)
        consumer.close()


def test_holding_through_the_loss_costs_the_odometrys_drift_and_continuity_its_reference(zenoh_pair,
                                                                                        navigate_session):
    """A localizer that holds map -> odom through the loss, then anchors the new map by continuity."""
    pub_session, sub_session = zenoh_pair
    truth = tc.load_truth(navigate_session)
    lost = truth.navigation["tracking_loss"]
    last, first = truth.robot_ns(lost["last_pose_ns"]), truth.robot_ns(lost["first_pose_ns"])
    a = int(np.argmin(np.abs(truth.odom_stamps - last)))
    b = int(np.argmin(np.abs(truth.odom_stamps - first)))
    E = truth.map_T_odom[a] @ np.linalg.inv(truth.map_T_odom[b])

    def localizer(i, _stamp):
        if i <= a:
            return truth.map_T_odom[i]
        if i < b:
            return truth.map_T_odom[a]  # held: the odometry carries the robot
        return E @ truth.map_T_odom[i]  # the new map anchored where dead reckoning put the robot

    consumer = tc.TfConsumer(sub_session, "t/hold", cache_time=1000.0)
    replay_localizer(pub_session, consumer, navigate_session, localizer, "t/hold")
    intervals = truth.intervals()
    errors = tc.footprint_errors(consumer.footprints(), truth, intervals)
    assert errors["before_loss"].max < 3e-4, str(errors["before_loss"])
    # Through the loss the error grows to the odometry's drift over it, which scenario.yaml states.
    assert abs(errors["loss"].max - lost["odometry_drift"]) < 2e-3, (str(errors["loss"]), lost)
    # (on a straight leg the heading drifts little: the drift's and the odometry's white noise, 1 mrad a message)
    assert math.radians(errors["loss"].yaw_max) < lost["odometry_yaw_drift"] + 0.006
    # After it the error is the continuity reference's.
    reference = tc.continuity_reference(truth)
    assert reference.n > 0 and reference.rms > 1e-3
    assert abs(errors["after"].rms - reference.rms) < 5e-4, (str(errors["after"]), str(reference))
    assert abs(errors["after"].yaw_rms - reference.yaw_rms) < 0.01
    # And the transform never stopped: no silence longer than the odometry's period.
    stamps = np.array([x.stamp for x in consumer.transforms("map", "odom")])
    assert np.diff(stamps).max() < 0.03 * S
    consumer.close()


# ----------------------------------------------------------------------------- the pose and its covariance


def test_pose_consumer_measures_covariance_honesty(zenoh_pair, navigate_session):
    pub_session, sub_session = zenoh_pair
    truth = tc.load_truth(navigate_session)
    consumer = tc.PoseConsumer(sub_session, "t/pose")
    pubs = publishers(pub_session, "t/pose", "pose")
    last: list[bytes] = []
    # The pose kept for late joiners: a queryable answering with the last one, as a latched output would.
    queryable = pub_session.declare_queryable("t/pose/pose", lambda q: q.reply("t/pose/pose", last[-1]))
    wait_matched(pubs)
    rng = np.random.default_rng(3)
    stamps = truth.robot_ns(truth.stamps[::10])
    true = truth.at(stamps)
    sigma = 0.02
    for i, s in enumerate(stamps):
        x, y, yaw = true[i] + [*rng.normal(0.0, sigma, 2), 0.0]
        # Reported: sigma for the first half, a third of it (over-confident) for the second.
        reported = sigma if i < len(stamps) // 2 else sigma / 3
        cov = np.diag([reported**2, reported**2, 0.0, 0.0, 0.0, 0.01**2])
        last.append(tc.encode_pose(int(s), "map", planar_matrix(x, y, yaw), cov))
        pubs["pose"].put(last[-1])
    wait_for(lambda: len(consumer.snapshot()) == len(stamps))
    poses = consumer.snapshot()
    assert [p.stamp for p in poses] == list(stamps) and {p.frame_id for p in poses} == {"map"}
    half = int(stamps[len(stamps) // 2])
    honest, n = tc.covariance_honesty(poses, truth, t1=half - 1)
    assert n == 2 * (len(stamps) // 2) and honest > 0.98  # 99.7 % within 3 sigma
    over, _ = tc.covariance_honesty(poses, truth, t0=half)
    assert 0.55 < over < 0.80  # within 1 true sigma: 68 %
    whole, n_all = tc.covariance_honesty(poses, truth)
    assert n_all == 2 * len(stamps) and over < whole < honest
    latest = consumer.latest()
    assert latest is not None and latest.stamp == stamps[-1]
    np.testing.assert_allclose(latest.covariance[0, 0], (sigma / 3) ** 2)
    queryable.undeclare()
    consumer.close()
