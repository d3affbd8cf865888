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
    path, short_by = env.maps.path_to(goal)
    assert len(path) > 1 and short_by == 0.0  # the straight line is blocked: a planned path
    _, reward, _, _, info = env.step(local_action(0.5, 0.3))
    assert not info["collided"] and reward != -15000.0
    assert np.hypot(*(env.world.xy - goal)) == pytest.approx(vfm.ROBOT_RADIUS_M, abs=0.01)
    assert info["moved_m"] > np.hypot(*(goal - start)) - vfm.ROBOT_RADIUS_M + 0.01  # not straight
    env.close()


def test_drive_into_wall_stops_with_collision_penalty(empty_cfg):
    cfg = vfm.load_config(None, "st-com", {"obstacles_min": 0, "obstacles_max": 0})
    env = make_env(cfg, xy=(1.25, 0.0), yaw=0.0)
    _, reward, _, _, info = env.step(0)  # straight ahead, 0.25 m, but the wall is 0.19 m away
    assert info["collided"] and reward == -15000.0
    limit = cfg.room_size_m / 2 - vfm.ROBOT_HULL_RADIUS_M
    assert limit - vfm.MOVE_STEP_M <= env.world.xy[0] <= limit
    assert info["moved_m"] == pytest.approx(env.world.xy[0] - 1.25, abs=1e-9)  # the partial segment counts
    assert env.distance_m == pytest.approx(info["moved_m"])
    assert not env.world.collides()
    # It can still turn away and drive off.
    _, reward, _, _, info = env.step(9)
    assert not info["collided"] and env.world.xy[0] < 1.25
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
