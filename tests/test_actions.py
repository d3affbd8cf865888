"""Action execution: straight drives, planned paths around obstacles, collisions, steering."""
import math

import numpy as np
import pytest

import vfm
from conftest import local_action, make_env


def test_spatial_action_drives_front_to_the_point(empty_cfg):
    env = make_env(empty_cfg)
    _, reward, _, _, info = env.step(local_action(0.3125, 0.0))
    assert not info["collided"] and reward > 0
    # the centre stops one robot radius short, so the front reaches the point
    assert env.world.xy[0] == pytest.approx(0.3125 - vfm.ROBOT_RADIUS_M, abs=1e-6)
    assert abs(env.world.xy[1]) < 1e-9
    assert info["moved_m"] == pytest.approx(0.3125 - vfm.ROBOT_RADIUS_M, abs=1e-6)
    env.close()


def test_spatial_action_to_the_side_turns_first(empty_cfg):
    env = make_env(empty_cfg)
    env.step(local_action(0.0, 0.4))  # 51 px = 0.398 m to the right
    assert env.world.yaw == pytest.approx(-math.pi / 2, abs=1e-6)
    assert env.world.xy[1] == pytest.approx(-(51 / vfm.PIXELS_PER_M - vfm.ROBOT_RADIUS_M), abs=1e-6)
    env.close()


def test_path_around_a_wall_of_obstacles_reaches_goal_without_collision(empty_cfg):
    wall = [(0.3, y) for y in (-0.1, 0.0, 0.1)]  # a 0.3 m wall, seen whole from the start
    env = make_env(empty_cfg, obstacles=wall)
    goal = vfm.spatial_goal(env.world.xy, env.world.yaw, local_action(0.5, 0.3))
    start = env.world.xy.copy()
    path, short_by = env.maps.plan.path_to(goal)
    assert len(path) > 1 and short_by == 0.0  # the straight line is blocked: a planned path
    _, reward, _, _, info = env.step(local_action(0.5, 0.3))
    assert not info["collided"] and reward != -15000.0
    assert np.hypot(*(env.world.xy - goal)) == pytest.approx(vfm.ROBOT_RADIUS_M, abs=0.01)
    assert info["moved_m"] > np.hypot(*(goal - start)) - vfm.ROBOT_RADIUS_M + 0.01  # not straight
    env.close()


def test_drive_into_wall_stops_with_collision_penalty_and_backs_off(empty_cfg):
    cfg = vfm.load_config(None, "st-com", {"obstacles_min": 0, "obstacles_max": 0})
    env = make_env(cfg, xy=(1.25, 0.0), yaw=0.0)
    _, reward, _, _, info = env.step(0)  # straight ahead, 0.25 m, but the wall is 0.19 m away
    assert info["collided"] and reward == -15000.0
    # It stopped at the wall, then reversed (a bump, not a stop at the face) until it stands outside
    # the configuration space, so the next plan starts from a pose the planner accepts.
    limit = cfg.room_size_m / 2 - vfm.ROBOT_HULL_RADIUS_M
    x = env.world.xy[0]
    assert limit - vfm.MOVE_STEP_M - vfm.BACKOFF_MAX_M <= x <= cfg.room_size_m / 2 - vfm.ROBOT_RADIUS_M
    assert not env.maps.blocked_at(env.world.xy) and not env.world.collides()
    assert env.world.yaw == 0.0  # reversing does not turn
    there_and_back = (limit - 1.25) + (limit - x)
    assert info["moved_m"] == pytest.approx(there_and_back, abs=vfm.MOVE_STEP_M)
    assert env.distance_m == pytest.approx(info["moved_m"])
    # It can still turn away and drive off.
    _, reward, _, _, info = env.step(9)
    assert not info["collided"] and env.world.xy[0] < 1.25
    env.close()


def test_a_bump_beside_the_robot_becomes_a_known_obstacle(empty_cfg):
    # An obstacle's corner beside the robot, behind its sensor's 90 deg view: only the bump reveals it.
    env = make_env(empty_cfg, xy=(0.0, 0.0), yaw=0.0, obstacles=[(-0.03, 0.109)])
    corner_row, corner_col = env.maps.to_px(np.array([0.02, 0.059]))
    assert not (env.maps.seg == vfm.OBSTACLE).any()  # unseen so far
    _, _, _, _, info = env.step(local_action(0.26, -0.15))  # 30 deg to the left, past the corner
    assert info["collided"]
    near = env.maps.seg[corner_row - 2:corner_row + 3, corner_col - 2:corner_col + 3]
    assert (near == vfm.OBSTACLE).any() and env.maps.cspace[corner_row, corner_col]
    assert not env.maps.blocked_at(env.world.xy)  # it backed off out of the new configuration space
    env.close()


def test_pressed_against_an_obstacle_the_robot_gets_past_it(empty_cfg):
    """The stuck-after-contact trap: pressed against an obstacle with the goal beyond it, repeating
    the command to that goal gets the robot past in a few commands."""
    gap = 0.0005  # half a millimetre between the robot's hull and the obstacle's face
    centre = vfm.ROBOT_HULL_RADIUS_M + empty_cfg.obstacle_size_m / 2 + gap
    diagonal = (vfm.ROBOT_HULL_RADIUS_M + empty_cfg.obstacle_size_m / math.sqrt(2) + gap) / math.sqrt(2)
    for obstacle in ([(centre, 0.0)], [(centre, 0.03)], [(diagonal, -diagonal)]):  # ahead, off-centre, corner
        env = make_env(empty_cfg, xy=(0.0, 0.0), yaw=0.0, obstacles=obstacle)
        goal = np.array([0.45, 0.0])
        for _ in range(4):
            d = goal - env.world.xy
            yaw = env.world.yaw
            fwd = d[0] * math.cos(yaw) + d[1] * math.sin(yaw)
            right = d[0] * math.sin(yaw) - d[1] * math.cos(yaw)
            env.step(local_action(float(np.clip(fwd, -0.45, 0.45)), float(np.clip(right, -0.45, 0.45))))
            if np.hypot(*(env.world.xy - goal)) < vfm.ROBOT_RADIUS_M + 0.03:
                break
        assert np.hypot(*(env.world.xy - goal)) < vfm.ROBOT_RADIUS_M + 0.03, obstacle
        assert env.stuck_streak <= 1
        env.close()


def test_no_movement_is_penalised(empty_cfg):
    env = make_env(empty_cfg)
    _, reward, _, _, info = env.step(local_action(0.0, 0.0))
    assert info["no_movement"] and reward == -15000.0
    env.close()


def test_steering_commands_turn_by_20_degrees():
    cfg = vfm.load_config(None, "st-com", {"obstacles_min": 0, "obstacles_max": 0})
    env = make_env(cfg)
    assert env.action_space.n == 18
    env.step(9)  # 180 degrees
    assert abs(abs(env.world.yaw) - math.pi) < 1e-6
    assert env.world.xy[0] == pytest.approx(-0.25, abs=1e-6)
    env.step(1)  # +20 degrees from the new heading
    assert env.world.yaw == pytest.approx(math.pi + math.radians(20) - 2 * math.pi, abs=1e-6)
    env.close()


def test_a_steering_command_into_a_known_wall_is_not_a_valid_action():
    """The wall loop of ST-COM (two commands into a known wall in turn, each a -15000 bump that
    leaves the robot where it was): a heading whose straight drive enters the known configuration
    space is masked; every heading that bumps is masked, and only headings towards the wall are (the
    configuration space uses the bounding radius, so a steep one that would just graze past counts)."""
    cfg = vfm.load_config(None, "st-com", {"obstacles_min": 0, "obstacles_max": 0})
    env = make_env(cfg, xy=(1.25, 0.0), yaw=0.0)  # the wall 0.19 m ahead, seen at reset
    mask = env.action_mask()
    env.close()
    assert not mask[0] and mask[9] and 0 < mask.sum() < 18
    for action in range(18):
        env = make_env(cfg, xy=(1.25, 0.0), yaw=0.0)
        _, _, _, _, info = env.step(action)
        env.close()
        if info["collided"]:
            assert not mask[action], action
        if not mask[action]:
            assert math.cos(2 * math.pi * action / 18) > 0.5, action  # within 60 degrees of the wall


def test_scans_during_motion_every_5cm(empty_cfg):
    env = make_env(empty_cfg)
    scans = env.maps.scans
    _, _, _, _, info = env.step(local_action(0.5, 0.0))  # 0.436 m straight
    assert info["moved_m"] == pytest.approx(0.436, abs=1e-3)
    # no gap over 5 cm: at least ceil(0.436 / 0.05) - 1 = 8 scans on the way, plus one at the end
    assert env.maps.scans - scans == 9
    trail = np.array(env.trail[-9:])
    assert np.hypot(*np.diff(trail, axis=0).T).max() <= 0.05 + 1e-9
    env.close()


def test_truncate_path():
    pts = vfm.truncate_path(np.zeros(2), [np.array([1.0, 0.0]), np.array([1.0, 1.0])], 0.5)
    assert len(pts) == 2 and np.allclose(pts[-1], [1.0, 0.5])
    assert vfm.truncate_path(np.zeros(2), [np.array([0.05, 0.0])], 0.064) == []


def test_a_pixel_sealed_off_behind_known_walls_is_not_a_valid_action(empty_cfg):
    """The corner trap: facing out of a corner whose walls are known, a pixel behind the walls is
    unknown (not an obstacle) but unreachable; going there leaves the robot where it stands, so it
    must not be an action. Pixels at the walls' faces, which the robot's disk can cover, stay valid."""
    half = empty_cfg.room_size_m / 2
    env = make_env(empty_cfg, xy=(half - 0.1, -(half - 0.1)), yaw=-math.pi / 4)
    along = np.linspace(-half, half, 800)
    env.maps.mark_contact(np.concatenate([np.stack([np.full_like(along, half), along], 1),
                                          np.stack([along, np.full_like(along, -half)], 1)]))
    env.step(local_action(0.0, 0.0))  # a command that goes nowhere: the robot replans with both walls known
    mask = env.action_mask()
    behind, at_face, free = local_action(0.26, 0.0), local_action(0.08, 0.0), local_action(-0.3, 0.0)
    assert env.state.overhead.reshape(-1)[behind] == vfm.UNKNOWN
    assert not mask[behind] and mask[at_face] and mask[free]
    rng = np.random.default_rng(0)
    assert all(mask[vfm.random_policy(env, rng)] for _ in range(200))
    # What the mask prevents: the first such command ends at the reachable point nearest the pixel,
    # every later one there goes nowhere (the failed-move penalty, and the same state again).
    env.step(behind)
    start = env.world.xy.copy()
    _, _, _, _, info = env.step(behind)
    assert np.hypot(*(env.world.xy - start)) < vfm.STUCK_MOVE_M and info["no_movement"]
    assert not env.action_mask()[behind]
    env.close()


def test_with_nothing_known_in_reach_every_unknown_pixel_is_valid(empty_cfg):
    env = make_env(empty_cfg)
    assert not env.maps.plan.blocked.any() and env.state.reachable.all()
    assert np.array_equal(env.action_mask(), vfm.valid_actions(env.state.overhead, env.state.reachable).reshape(-1))
    env.close()


def test_pixels_that_command_nothing_are_not_actions(empty_cfg):
    """The robot's centre and the pixels just ahead of it (closer than a radius, dead ahead) stop it
    a radius short without moving and face them without turning: the no-movement penalty and the
    same state again, which a greedy policy repeats (a cpu-profile SAM-VFM-SIG model did, 50 times in
    a corner of seed-1 room 0). They are masked; a pixel beside them (a turn on the spot) is not."""
    no_op = np.flatnonzero(vfm.LOCAL_NO_OP.reshape(-1))
    assert no_op.size == 9 and local_action(0.0, 0.0) in no_op and local_action(0.06, 0.0) in no_op
    for action in no_op:
        env = make_env(empty_cfg)
        assert not env.action_mask()[action]
        _, reward, _, _, info = env.step(int(action))
        assert info["no_movement"] and reward == -15000.0
        env.close()
    env = make_env(empty_cfg)
    beside = local_action(0.06, 0.016)  # 15 degrees to the right: a turn on the spot
    assert env.action_mask()[beside]
    _, _, _, _, info = env.step(beside)
    assert not info["no_movement"] and env.world.yaw == pytest.approx(-math.atan2(2, 8), abs=1e-6)  # 2 px right, 8 ahead
    env.close()
