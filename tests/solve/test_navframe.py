"""The navigation map (solve.navframe): levelling, the segments' graph, map -> odom, loss and relocalization."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from estimator.config import Config, NavConfig
from estimator.core.events import Event, Reason
from estimator.core.interface import FootprintEstimate, InitialPose, OdomSample
from estimator.solve import navframe as nf
from tests.support.nav_world import FOOTPRINT_COV, World, floor_of, run, y_up

TOLERANCE = NavConfig().transform_tolerance


def planar_error(a: nf.Planar, b: nf.Planar) -> tuple[float, float]:
    return math.hypot(a[0] - b[0], a[1] - b[1]), abs(nf.wrap(a[2] - b[2]))


def poses_of(updates) -> list[tuple[float, nf.Planar, np.ndarray]]:
    return [(u.pose.stamp, nf.planar(u.pose.map_T_footprint), u.pose.covariance_ros) for _, k, u in updates
            if k != "initial" and u.pose is not None]


def map_odom_of(updates) -> list[tuple[float, nf.Planar]]:
    out = []
    for _, k, u in updates:
        if k == "initial":
            u = u[0]
            if u is None:
                continue
        out += [(tr.stamp, nf.planar(tr.parent_T_child)) for tr in u.transforms if tr.child == "odom"]
    return out


# --------------------------------------------------------------------------- planar math, levelling, drift


def test_planar_algebra_is_gtsams_pose2() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = tuple(rng.uniform(-5, 5, 2)) + (float(rng.uniform(-3, 3)),)
        b = tuple(rng.uniform(-5, 5, 2)) + (float(rng.uniform(-3, 3)),)
        ref = gtsam.Pose2(*a).compose(gtsam.Pose2(*b))
        got = nf.compose(a, b)
        np.testing.assert_allclose([got[0], got[1]], [ref.x(), ref.y()], atol=1e-12)
        assert abs(nf.wrap(got[2] - ref.theta())) < 1e-12
        inv = gtsam.Pose2(*a).inverse()
        np.testing.assert_allclose(nf.inverse(a)[:2], [inv.x(), inv.y()], atol=1e-12)
        np.testing.assert_allclose(nf.planar(nf.lift(a))[:2], a[:2], atol=1e-12)
        assert abs(nf.wrap(nf.planar(nf.lift(a))[2] - a[2])) < 1e-12


def test_levelling_puts_the_floor_at_z0_with_its_normal_up() -> None:
    rng = np.random.default_rng(1)
    for _ in range(10):
        D = y_up(float(rng.uniform(-3, 3)), tuple(rng.uniform(-3, 3, 3)))
        D[:3, :3] = D[:3, :3] @ gtsam.Rot3.Expmap(rng.normal(0, 0.05, 3)).matrix()  # a slightly tilted map too
        plane = floor_of(D)
        L = nf.level_transform(plane)
        np.testing.assert_allclose(L[:3, :3] @ plane[:3], [0, 0, 1], atol=1e-12)
        # Points of the floor land on z = 0.
        for _ in range(5):
            p_map = np.array([*rng.uniform(-5, 5, 2), 0.0, 1.0])
            p_dev = D @ p_map
            assert abs((L @ p_dev)[2]) < 1e-12


def test_odometry_drift_covariance_matches_drawn_scale_errors() -> None:
    """Monte Carlo: odometry paths with scale errors drawn at the configured sigmas spread as ``OdomDrift`` says."""
    rng = np.random.default_rng(2)
    k_d, k_t = 0.02, 0.03
    # A true path: drive 2 m, turn 90 deg, drive 1.5 m (steps of 2 cm / 1 deg).
    steps = [(0.02, 0.0, 0.0)] * 100 + [(0.0, 0.0, math.radians(1.0))] * 90 + [(0.02, 0.0, 0.0)] * 75
    start = (0.3, -0.2, 0.4)
    drift = nf.OdomDrift(start, k_d, k_t, 0.0, 0.0)
    o = start
    for st in steps:
        o = nf.compose(o, st)
        drift.extend(o)
    motion, C = drift.at(o)
    ends = []
    for _ in range(3000):
        sd, stt = rng.normal(0, k_d), rng.normal(0, k_t)
        p = nf.IDENTITY
        for dx, dy, dth in steps:
            p = nf.compose(p, (dx * (1 + sd), dy * (1 + sd), dth * (1 + stt)))
        ends.append(p)
    E = np.array(ends)
    E[:, 2] = [nf.wrap(v - motion[2]) for v in E[:, 2]]
    emp = np.cov((E - np.array([motion[0], motion[1], 0.0])).T)
    assert np.allclose(np.diag(emp), np.diag(C), rtol=0.15, atol=1e-6)
    assert abs(emp[0, 1] - C[0, 1]) < 0.15 * math.sqrt(C[0, 0] * C[1, 1])


def test_carried_covariance_is_the_lever_of_the_start() -> None:
    start, cov0 = (1.0, 2.0, 0.5), np.diag([1e-4, 4e-4, 1e-4])
    end, cov = nf.carried(start, cov0, (3.0, 0.0, 0.0), np.zeros((3, 3)))
    # A yaw error at the start of 1e-2 rad moves a point 3 m ahead by 3e-2 m sideways.
    side = np.array([-math.sin(0.5), math.cos(0.5)])
    var_side = side @ cov[:2, :2] @ side
    assert var_side == pytest.approx(side @ cov0[:2, :2] @ side + 9.0 * 1e-4, rel=1e-9)
    assert end == pytest.approx(nf.compose(start, (3.0, 0.0, 0.0)))


# --------------------------------------------------------------------------- the graph


def test_anchor_prior_covariance_is_propagated_through_the_footprint() -> None:
    """One segment anchored by one initial pose: the footprint's covariance in map is the initial pose's."""
    graph = nf.NavGraph()
    seg = graph.segment(0)
    seg.floor.add(floor_of(y_up(0.7, (0.5, -1.2, 0.3))))
    seg.relevel()
    F = y_up(0.7, (0.5, -1.2, 0.3)) @ nf.lift((4.0, -3.0, 1.1))
    cov = np.array([[4e-4, 1e-4, 2e-5], [1e-4, 9e-4, -3e-5], [2e-5, -3e-5, 2.5e-3]])
    graph.anchors.append(nf.Anchor(0, F, nf.IDENTITY, (4.0, -3.0, 1.1), cov, "initialpose"))
    assert graph.solve()
    T = nf.compose(seg.P, seg.leveled(F))
    assert planar_error(T, (4.0, -3.0, 1.1))[0] < 1e-9
    K = nf.lever(seg.P, T)
    np.testing.assert_allclose(K @ seg.P_cov @ K.T, cov, rtol=1e-6, atol=1e-12)


def test_link_carries_a_segment_into_the_next_with_the_links_covariance() -> None:
    graph = nf.NavGraph()
    maps = [y_up(0.7, (0.5, -1.2, 0.3)), y_up(-1.9, (3.0, 0.4, -1.0))]
    for sid, D in enumerate(maps):
        graph.segment(sid).floor.add(floor_of(D))
        graph.segment(sid).relevel()
    A, B = (1.0, 1.0, 0.2), (2.5, 1.4, 1.0)
    F_a, F_b = maps[0] @ nf.lift(A), maps[1] @ nf.lift(B)
    tiny = np.diag([1e-12] * 3)
    graph.anchors.append(nf.Anchor(0, F_a, nf.IDENTITY, A, tiny, "initialpose"))
    C_link = np.diag([4e-4, 1e-4, 9e-4])
    graph.links.append(nf.Link(0, F_a, 1, F_b, nf.between(A, B), C_link))
    assert graph.solve()
    seg = graph.segments[1]
    T_b = nf.compose(seg.P, seg.leveled(F_b))
    assert planar_error(T_b, B)[0] < 1e-9 and planar_error(T_b, B)[1] < 1e-9
    K = nf.lever(seg.P, T_b)
    np.testing.assert_allclose(K @ seg.P_cov @ K.T, C_link, rtol=1e-5, atol=1e-11)


# --------------------------------------------------------------------------- the localizer


def test_initial_pose_anchors_the_map_and_map_odom_composes_with_odometry_to_the_truth() -> None:
    world = World(duration=20.0)
    nav = nf.NavFrame(Config())
    updates = run(nav, world, initial_at=world.start + 5.0)
    after = [(t, T) for t, T, _ in poses_of(updates) if t > world.start + 5.0]
    errs = [planar_error(T, world.truth(t)) for t, T in after]
    assert max(e for e, _ in errs) < 1e-6 and max(a for _, a in errs) < 1e-6
    # map -> odom, post-dated by the tolerance, times the odometry at the device stamp is the truth.
    odom = dict(world.odometry())
    stamps = sorted(odom)
    checked = 0
    for stamp, M in map_odom_of(updates):
        u = stamp - TOLERANCE
        if u <= world.start + 5.1:
            continue
        i = int(np.searchsorted(stamps, u))
        o = nf.interpolate(odom[stamps[i - 1]], odom[stamps[i]], (u - stamps[i - 1]) / (stamps[i] - stamps[i - 1]))
        e = planar_error(nf.compose(M, o), world.truth(u))
        assert e[0] < 2e-4 and e[1] < 1e-5  # (odometry interpolated linearly between 50 Hz samples)
        checked += 1
    assert checked > 300
    assert nav.health()["anchor"] == "initialpose"


def test_without_an_initial_pose_the_first_footprint_is_the_origin_and_status_says_so() -> None:
    world = World(duration=5.0)
    nav = nf.NavFrame(Config())
    updates = run(nav, world)
    t0, T0, _ = poses_of(updates)[0]
    assert planar_error(T0, nf.IDENTITY) == pytest.approx((0.0, 0.0), abs=1e-9)
    # Later footprints: the truth seen from the first one.
    t, T, _ = poses_of(updates)[-1]
    e = planar_error(T, nf.between(world.truth(t0), world.truth(t)))
    assert e[0] < 1e-9 and e[1] < 1e-9
    health = nav.health()
    assert health["anchor"] == "first_footprint" and "first footprint" in health["anchor_note"]


def test_an_initial_pose_stamped_earlier_is_carried_by_odometry_to_its_reference() -> None:
    """RViz's pose refers to its own stamp: the robot moved since; the odometry of that stretch is applied."""
    world = World(duration=20.0)
    nav = nf.NavFrame(Config())
    run(nav, world, until=world.start + 10.0)
    # The pose of the truth 1.5 s ago (the robot drives at 0.4 m/s: 0.6 m back).
    stamp = world.start + 8.5
    update, notes = nav.on_initial_pose(world.initial_pose(stamp))
    assert notes == []
    T = nf.planar(update.pose.map_T_footprint)
    e = planar_error(T, world.truth(update.pose.stamp))
    assert e[0] < 1e-3 and e[1] < 1e-4


def test_the_pose_covariance_is_the_anchor_s_carried_by_the_lever() -> None:
    world = World(duration=30.0)
    nav = nf.NavFrame(Config())
    updates = run(nav, world, initial_at=world.start + 2.0)
    t, T, C = poses_of(updates)[-1]
    # The initial pose's yaw sigma (0.01 rad) times the distance driven since is the sideways sigma.
    d = math.dist(world.truth(world.start + 2.0)[:2], T[:2])
    heading = T[2] - math.atan2(T[1] - world.truth(world.start + 2.0)[1], T[0] - world.truth(world.start + 2.0)[0])
    assert d > 5.0
    assert math.sqrt(C[5, 5]) == pytest.approx(0.01, rel=0.05)
    assert math.sqrt(C[0, 0] + C[1, 1]) > 0.01 * d * 0.9  # the lever (plus the anchor's 1 cm)
    assert C[2, 2] == C[3, 3] == C[4, 4] == 0.0  # planar: only x, y, yaw filled
    assert abs(heading) < 4  # (the drive goes forward)


def test_map_odom_waits_for_odometry_covering_its_stamp() -> None:
    world = World(duration=4.0)
    nav = nf.NavFrame(Config())
    fp = FootprintEstimate(world.start + 1.0, "map", world.footprint(world.start + 1.0), FOOTPRINT_COV,
                           robot_stamp=world.start + 1.0)
    nav.on_odom(OdomSample(world.start + 0.98, "odom", "base_footprint", np.eye(4)))
    update = nav.on_footprint(fp, Event.OK)
    assert update.transforms == () and update.pose is not None  # the pose goes out at once
    later = nav.on_odom(OdomSample(world.start + 1.02, "odom", "base_footprint", nf.lift((0.01, 0.0, 0.0))))
    assert later is not None and len(later.transforms) == 1
    tf = later.transforms[0]
    assert (tf.parent, tf.child) == ("map", "odom")
    assert tf.stamp == pytest.approx(world.start + 1.0 + TOLERANCE, abs=1e-12)
    # Odometry interpolated at the device stamp: half way, 5 mm.
    expected = nf.compose(nf.planar(update.pose.map_T_footprint), nf.inverse((0.005, 0.0, 0.0)))
    assert planar_error(nf.planar(tf.parent_T_child), expected)[0] < 1e-12


def test_a_robot_without_odometry_gets_map_to_footprint() -> None:
    world = World(duration=3.0)
    nav = nf.NavFrame(Config())
    last = None
    for t in world.device_stamps():
        last = nav.on_footprint(FootprintEstimate(t, "map", world.footprint(t), FOOTPRINT_COV, robot_stamp=t),
                                Event.OK)
    assert last is not None and len(last.transforms) == 1
    tf = last.transforms[0]
    assert (tf.parent, tf.child) == ("map", "footprint") and tf.stamp == pytest.approx(last.pose.stamp + TOLERANCE)
    assert nav.resend() is not None and nav.resend().child == "footprint"


def test_tracking_loss_odometry_carries_the_pose_and_its_covariance_grows() -> None:
    world = World(duration=30.0, losses=[(65.0, 73.0)], distance_scale=1.015, turning_scale=0.98)
    nav = nf.NavFrame(Config())
    healths = []

    def watch(t, kind, update):
        if 66.0 < t < 72.9 and kind == "odom":
            healths.append(nav.health())

    updates = run(nav, world, initial_at=world.start + 2.0, on_update=watch)
    assert healths and all(h["tracking"] == "lost" for h in healths[-10:])
    assert healths[-1]["lost_for_s"] == pytest.approx(72.9 - 65.0, abs=0.2)
    lost = [(t, T, C) for t, T, C in poses_of(updates) if 65.0 < t < 73.0]
    assert len(lost) > 100  # /pose follows odometry through the loss (at nav.tf_rate)
    sig = [math.sqrt(C[0, 0] + C[1, 1]) for _, _, C in lost]
    # 8 s at 0.4 m/s with a 2 % distance sigma alone is 6 cm more (in quadrature).
    assert sig[-1] ** 2 > sig[0] ** 2 + 0.05**2 and all(b >= a - 1e-9 for a, b in zip(sig, sig[1:]))
    for t, T, C in lost:  # honest: the odometry's drift is within 3 sigma
        dx, dy = T[0] - world.truth(t)[0], T[1] - world.truth(t)[1]
        assert abs(dx) <= 3 * math.sqrt(C[0, 0]) and abs(dy) <= 3 * math.sqrt(C[1, 1])
    # map -> odom is held through the loss: nothing new is computed for it.
    held = [M for s, M in map_odom_of(updates) if 65.0 + TOLERANCE < s < 73.0 + TOLERANCE]
    assert held == []
    assert nav.resend() is not None


def test_relocalization_into_a_new_map_is_anchored_by_continuity_without_a_jump() -> None:
    world = World(duration=40.0, maps=[y_up(0.7, (0.5, -1.2, 0.3)), y_up(-1.9, (3.0, 0.4, -1.0))],
                  switches=[73.0], losses=[(65.0, 73.0)])
    nav = nf.NavFrame(Config())
    updates = run(nav, world, initial_at=world.start + 2.0, floors=1.0)
    health = nav.health()
    assert health["map_segment"] == 1 and health["relocalizations"] == 1
    assert health["map_T_devicemap"]["level"] == "floor"
    # Exact odometry: the new map is placed exactly, so the footprints after are the truth; the first one
    # came before the odometry of its stamp (it holds the latest: 13 ms of driving short), and the link
    # took the odometry again when it came.
    after = [(t, T) for t, T, _ in poses_of(updates) if t >= 73.0]
    assert planar_error(after[0][1], world.truth(after[0][0]))[0] < 0.4 * 0.02
    assert max(planar_error(T, world.truth(t))[0] for t, T in after[1:]) < 1e-5  # (odometry interpolated linearly)
    # map -> odom after the return equals the one before the loss.
    mo = map_odom_of(updates)
    before = [M for s, M in mo if s - TOLERANCE < 65.0][-1]
    first = [M for s, M in mo if s - TOLERANCE >= 73.0][0]
    assert planar_error(before, first)[0] < 1e-6 and planar_error(before, first)[1] < 1e-7
    # T_map_devicemap of the new map is the true one (its floor levelled it, its x, y, yaw continued).
    M, _ = nav.map_T_devicemap(1)
    np.testing.assert_allclose(M, np.linalg.inv(world.maps[1]), atol=1e-5)  # (odometry interpolated linearly)


def test_relocalization_with_drifting_odometry_is_honest_about_the_anchor() -> None:
    world = World(duration=45.0, maps=[y_up(0.7, (0.5, -1.2, 0.3)), y_up(-1.9, (3.0, 0.4, -1.0))],
                  switches=[73.0], losses=[(65.0, 73.0)], distance_scale=0.985, turning_scale=1.02)
    nav = nf.NavFrame(Config())
    updates = run(nav, world, initial_at=world.start + 2.0, floors=1.0)
    after = [(t, T, C) for t, T, C in poses_of(updates) if t >= 73.0]
    errors = [planar_error(T, world.truth(t))[0] for t, T, _ in after]
    assert max(errors) > 0.01  # the odometry's drift over the loss stays (nothing else says where the new map is)
    within = np.mean([abs(T[0] - world.truth(t)[0]) <= 3 * math.sqrt(C[0, 0]) and
                      abs(T[1] - world.truth(t)[1]) <= 3 * math.sqrt(C[1, 1]) for t, T, C in after])
    assert within == 1.0
    # The first footprint after the loss is where odometry carried the last one: no jump.
    (t_last, T_last, _), = [p for p in poses_of(updates) if p[0] < 73.0][-1:]
    t_first, T_first, _ = after[0]
    assert planar_error(T_first, [T for t, T, _ in poses_of(updates) if t < 73.0][-1])[0] < 0.05


def test_coming_back_in_the_same_map_keeps_the_segment() -> None:
    world = World(duration=30.0, losses=[(65.0, 73.0)], distance_scale=1.01, turning_scale=0.99)
    nav = nf.NavFrame(Config())
    updates = run(nav, world, initial_at=world.start + 2.0, floors=1.0)
    health = nav.health()
    assert health["map_segment"] == 0 and health["relocalizations"] == 0 and health["same_map_returns"] == 1
    after = [(t, T) for t, T, _ in poses_of(updates) if t >= 73.0]
    assert max(planar_error(T, world.truth(t))[0] for t, T in after) < 1e-6  # the device's footprint wins


def test_a_jump_and_its_return_go_back_to_the_map_before_the_jump() -> None:
    world = World(duration=20.0)
    nav = nf.NavFrame(Config())
    run(nav, world, initial_at=world.start + 1.0, until=world.start + 10.0)
    other = y_up(2.0, (1.0, 1.0, 1.0))
    t = world.start + 10.0
    nav.on_odom(OdomSample(t, "odom", "base_footprint", np.eye(4)))
    jumped = nav.on_footprint(FootprintEstimate(t, "map", other @ nf.lift(world.truth(t)), FOOTPRINT_COV,
                                                robot_stamp=t), Event.JUMP)
    assert jumped.map_segment == 1
    back = nav.on_footprint(FootprintEstimate(t + 0.1, "map", world.footprint(t + 0.1), FOOTPRINT_COV,
                                              robot_stamp=t + 0.1), Event.RETURN)
    assert back.map_segment == 0
    assert planar_error(nf.planar(back.pose.map_T_footprint), world.truth(t + 0.1))[0] < 1e-6


def test_a_floor_during_the_loss_belongs_to_the_map_the_device_comes_back_in() -> None:
    maps = [y_up(0.7, (0.5, -1.2, 0.3)), y_up(-1.9, (3.0, 0.4, -1.0))]
    world = World(duration=30.0, maps=maps, switches=[73.0], losses=[(65.0, 73.0)])
    nav = nf.NavFrame(Config())
    run(nav, world, initial_at=world.start + 2.0, until=70.0)
    assert nav.health()["tracking"] == "lost"
    assert nav.on_floor(world.floor(73.0)) is False  # held, not for the estimator's old map
    t = 73.0
    update = nav.on_footprint(FootprintEstimate(t, "map", world.footprint(t), FOOTPRINT_COV, robot_stamp=t),
                              Event.GAP)
    assert update.map_segment == 1 and len(update.floors) == 1
    assert nav.graph.segments[1].level_source == "floor"


def test_initial_pose_while_lost_re_anchors_through_odometry() -> None:
    world = World(duration=30.0, losses=[(65.0, 73.0)], distance_scale=1.03)
    nav = nf.NavFrame(Config())
    run(nav, world, initial_at=world.start + 2.0, until=70.0)
    stamp = 69.9
    update, notes = nav.on_initial_pose(world.initial_pose(stamp, sigma=0.001))
    assert [r for r, _ in notes] == [Reason.WHILE_TRACKING_LOST]
    # The pose now is the one given (the odometry's drift since the last footprint undone).
    assert planar_error(nf.planar(update.pose.map_T_footprint), world.truth(update.pose.stamp))[0] < 0.005
    assert update.resend is not None


def test_an_initial_pose_before_any_footprint_waits_for_the_first() -> None:
    world = World(duration=5.0)
    nav = nf.NavFrame(Config())
    update, notes = nav.on_initial_pose(world.initial_pose(world.start))
    assert update is None and [r for r, _ in notes] == [Reason.BEFORE_FIRST_FOOTPRINT]
    updates = run(nav, world)
    t, T, _ = poses_of(updates)[-1]
    assert planar_error(T, world.truth(t))[0] < 1e-6
    assert nav.health()["anchor"] == "initialpose"


def test_state_restores_the_map_and_continues_without_a_jump() -> None:
    world = World(duration=30.0, distance_scale=1.01)
    nav = nf.NavFrame(Config())
    updates = run(nav, world, initial_at=world.start + 2.0, floors=1.0, until=world.start + 15.0)
    state = nav.state()
    last_mo = map_odom_of(updates)[-1][1]
    fresh = nf.NavFrame(Config())
    fresh.restore(state)
    assert fresh.resend() is not None and planar_error(nf.planar(fresh.resend().parent_T_child), last_mo)[0] < 1e-9
    # Down for 2 s; then the same device map.
    later = [e for e in world.events() if e[0] >= world.start + 17.0]
    out = []
    for t, kind, item in later[:200]:
        if kind == "odom":
            u = fresh.on_odom(item)
        else:
            u = fresh.on_footprint(*item)
        if u is not None:
            out.append((t, kind, u))
    mo = map_odom_of(out)
    assert mo and planar_error(mo[0][1], last_mo)[0] < 0.02
    M0, _ = nav.map_T_devicemap(0)
    M1, _ = fresh.map_T_devicemap(0)
    np.testing.assert_allclose(M0, M1, atol=1e-9)
    assert fresh.health()["map_segment"] == 0 and fresh.health()["relocalizations"] == 0


def test_state_restored_but_the_device_in_another_map_links_by_odometry() -> None:
    world = World(duration=30.0)
    nav = nf.NavFrame(Config())
    run(nav, world, initial_at=world.start + 2.0, floors=1.0, until=world.start + 15.0)
    fresh = nf.NavFrame(Config())
    fresh.restore(nav.state())
    other = World(duration=30.0, maps=[y_up(-2.2, (2.0, 0.0, 1.0))])
    out = []
    for t, kind, item in [e for e in other.events() if e[0] >= other.start + 17.0][:200]:
        u = fresh.on_odom(item) if kind == "odom" else fresh.on_footprint(*item)
        if u is not None:
            out.append((t, kind, u))
    assert fresh.health()["relocalizations"] == 1 and fresh.health()["map_segment"] == 1
    t, T, _ = poses_of(out)[-1]
    assert planar_error(T, world.truth(t))[0] < 1e-6


def test_publish_odom_gives_a_continuous_odom_to_footprint_across_a_relocalization() -> None:
    maps = [y_up(0.7, (0.5, -1.2, 0.3)), y_up(-1.9, (3.0, 0.4, -1.0))]
    world = World(duration=30.0, maps=maps, switches=[70.0], losses=[(69.0, 70.0)])
    config = Config(nav=NavConfig(publish_odom=True))
    nav = nf.NavFrame(config)
    updates = run(nav, world, initial_at=world.start + 2.0)
    odom_fp = sorted((tr.stamp, nf.planar(tr.parent_T_child)) for _, k, u in updates if k != "initial"
                     for tr in u.transforms if tr.parent == "odom")
    # Never faster than the robot drives (0.4 m/s), the relocalization included: no jump.
    speeds = [math.dist(a[:2], b[:2]) / (tb - ta) for (ta, a), (tb, b) in zip(odom_fp, odom_fp[1:])]
    assert max(speeds) < 0.41
    # map -> odom times odom -> footprint is the footprint in map.
    _, _, last = updates[-1]
    mo = [tr for tr in last.transforms if tr.child == "odom"][0]
    of = [tr for tr in last.transforms if tr.parent == "odom"][0]
    T = nf.planar(mo.parent_T_child @ of.parent_T_child)
    assert planar_error(T, nf.planar(last.pose.map_T_footprint))[0] < 1e-9


def test_initial_pose_validation_names_the_rejection() -> None:
    from estimator.config import ValidationConfig
    from estimator.core.samples import InputReport
    from estimator.io import validate
    from estimator.io.messages import PoseValue

    good = PoseValue(10.0, "map", np.zeros(3), np.array([0, 0, 0, 1.0]))
    cov = np.diag([0.1, 0.1, 0, 0, 0, 0.1])
    for value, covariance, reason in [
        (PoseValue(10.0, "odom", np.zeros(3), np.array([0, 0, 0, 1.0])), cov, Reason.WRONG_FRAME),
        (PoseValue(10.0, "", np.zeros(3), np.array([0, 0, 0, 1.0])), cov, Reason.WRONG_FRAME),
        (PoseValue(10.0, "map", np.array([np.nan, 0, 0]), np.array([0, 0, 0, 1.0])), cov, Reason.NAN),
        (good, np.full((6, 6), np.nan), Reason.NAN),
        (good, -cov, Reason.BAD_COVARIANCE),
    ]:
        report = InputReport()
        assert validate.check_initial_pose(value, covariance, "initialpose", report, ValidationConfig(), "map") is None
        assert (("initialpose", reason) in report.counts), (reason, report.counts)
    report = InputReport()
    assert validate.check_initial_pose(good, cov, "initialpose", report, ValidationConfig(), "map") is not None


def test_per_pose_path_is_cheap() -> None:
    world = World(duration=10.0)
    nav = nf.NavFrame(Config())
    events = world.events()
    import time

    t0 = time.perf_counter()
    n = 0
    for _, kind, item in events:
        if kind == "odom":
            nav.on_odom(item)
        else:
            nav.on_footprint(*item)
            n += 1
    per = (time.perf_counter() - t0) / len(events)
    assert per < 1e-3, f"{1e6 * per:.0f} us per input"


def test_initial_pose_is_an_initial_pose_dataclass() -> None:
    p = InitialPose(1.0, "map", np.eye(4), np.eye(6))
    assert p.frame_id == "map"


def test_the_estimators_floor_is_per_map_segment(tmp_path) -> None:
    """A floor seen in one device map does not hold in another (``on_map_segment``); back, it holds again."""
    from estimator.config import RobotConfig
    from estimator.core.interface import FloorSample
    from estimator.solve.passthrough import PassThroughEstimator
    from tests.support.paths import ROOT

    config = Config(robot=RobotConfig(urdf=ROOT / "config" / "robots" / "rover.urdf", mount_frame="pan_tilt_head",
                                      footprint_frame="base_footprint"))
    est = PassThroughEstimator(config)
    est.on_floor(FloorSample(1.0, np.array([0.0, 1.0, 0.0, 1.2])))
    assert est._floor == [0.0, 1.0, 0.0, 1.2]
    est.on_map_segment(1)
    assert est._floor is None
    est.on_floor(FloorSample(2.0, np.array([0.0, 1.0, 0.0, 0.4])))
    est.on_map_segment(0)
    assert est._floor == [0.0, 1.0, 0.0, 1.2]
    est.on_map_segment(1)
    assert est._floor == [0.0, 1.0, 0.0, 0.4]


def test_the_online_estimator_takes_the_floor_of_the_map_it_is_in() -> None:
    from estimator.config import RobotConfig
    from estimator.core.interface import FloorSample
    from estimator.solve.online import OnlineEstimator
    from tests.support.paths import ROOT

    config = Config(robot=RobotConfig(urdf=ROOT / "config" / "robots" / "rover.urdf", mount_frame="pan_tilt_head",
                                      footprint_frame="base_footprint"))
    est = OnlineEstimator(config, background=False)
    est.on_floor(FloorSample(1.0, np.array([0.0, 1.0, 0.0, 1.2])))
    assert est.floor_plane() is not None and est.floor_plane()[3] == pytest.approx(1.2)
    est.on_map_segment(1)  # a new device map: its floor is not known yet, the old one does not hold
    assert est.floor_plane() is None and est.health()["floor"] is None
    est.on_floor(FloorSample(2.0, np.array([0.0, 1.0, 0.0, 0.4])))
    assert est.floor_plane()[3] == pytest.approx(0.4)
    est.on_map_segment(0)
    assert est.floor_plane()[3] == pytest.approx(1.2)
    est.close()
