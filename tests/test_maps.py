"""Sensing and maps: sensor footprint, occlusion, classes, VFM counting, local crops."""
import math

import numpy as np
import pytest

import vfm
from conftest import make_env


def test_sensor_footprint_in_open_space_is_the_sector(empty_cfg):
    env = make_env(empty_cfg)
    seen = env.maps.vfm > 0
    r, fov = empty_cfg.sensor_range_m, math.radians(empty_cfg.sensor_fov_deg)
    expected = 0.5 * fov * r ** 2 * vfm.PIXELS_PER_M ** 2  # sector area in pixels (~804)
    assert abs(seen.sum() - expected) / expected < 0.05
    # Every seen pixel lies inside the sector from the sensor origin.
    rows, cols = np.nonzero(seen)
    xy = env.maps.to_world(rows, cols)
    origin = np.array([vfm.SENSOR_OFFSET_M, 0.0])
    d = xy - origin
    assert np.hypot(d[:, 0], d[:, 1]).max() <= r + 1.5 / vfm.PIXELS_PER_M
    assert np.abs(np.arctan2(d[:, 1], d[:, 0])).max() <= fov / 2 + math.radians(2)
    assert (env.maps.seg[seen] == vfm.FLOOR).all()
    env.close()


@pytest.mark.parametrize("fov_deg", [90.0, 179.0])
def test_a_scan_looks_only_where_its_sector_can_reach_and_misses_no_pixel_of_it(empty_cfg, fov_deg):
    """integrate_scan works on the sector's bounding box (sector_window), not the square around the
    sensor: every pixel centre of the sector, at any heading (on the axes too), lies inside it."""
    import dataclasses
    maps = vfm.Maps(dataclasses.replace(empty_cfg, sensor_fov_deg=fov_deg))
    rng = np.random.default_rng(3)
    yaws = [0.0, math.pi / 2, -math.pi / 2, math.pi, -math.pi, math.pi / 4] + list(rng.uniform(-math.pi, math.pi, 300))
    half = math.radians(fov_deg) / 2 * (1 + 1 / 90)  # the half-angle integrate_scan asks for, a ray's half-step wider
    reach = int(math.ceil(empty_cfg.sensor_range_m * vfm.PIXELS_PER_M)) + 2
    for k, yaw in enumerate(yaws):
        origin = rng.uniform(-1.4, 1.4, 2) if k % 3 else np.array([1.49, -1.49])  # (the grid's corner, too)
        radius = empty_cfg.sensor_range_m * rng.uniform(0.05, 1.0)
        r0, r1, c0, c1 = maps.sector_window(origin, yaw, half, radius)
        orow, ocol = (int(v) for v in maps.to_px(origin))
        rows, cols = np.mgrid[max(orow - reach, 0):orow + reach + 1, max(ocol - reach, 0):ocol + reach + 1]
        d = maps.to_world(rows, cols) - origin
        inside = (np.hypot(d[..., 0], d[..., 1]) <= radius) & (
            np.abs(vfm.wrap_angle(np.arctan2(d[..., 1], d[..., 0]) - yaw)) <= half)
        assert inside.any()
        assert ((rows[inside] >= r0) & (rows[inside] < r1) & (cols[inside] >= c0) & (cols[inside] < c1)).all()
        assert (r1 - r0) * (c1 - c0) <= rows.size  # never more than the square it replaces


def test_obstacle_occludes_and_is_classified(empty_cfg):
    env = make_env(empty_cfg, obstacles=[(0.2, 0.0)])  # face at x = 0.15, in range
    seg = env.maps.seg
    row, col = env.maps.to_px(np.array([0.153, 0.0]))  # the surface pixel
    assert seg[row, col] == vfm.OBSTACLE
    behind_r, behind_c = env.maps.to_px(np.array([0.28, 0.0]))  # behind the cube, within range
    assert seg[behind_r, behind_c] == vfm.UNKNOWN
    # The configuration space grows around the obstacle pixels, by the robot radius, locally.
    r2, c2 = env.maps.to_px(np.array([0.16 - 0.05, 0.0]))
    assert env.maps.cspace[r2, c2]
    far_r, far_c = env.maps.to_px(np.array([-1.0, 0.0]))
    assert not env.maps.cspace[far_r, far_c]
    env.close()


def test_ray_hits_classified_wall_obstacle_target(empty_cfg):
    env = make_env(empty_cfg, xy=(1.3, 0.0), yaw=0.0, target=(1.0, -1.0), obstacles=[(1.3, -0.25)])
    env.world.set_pose(np.array([1.3, 0.0]), 0.0)
    dist, kind, _, _ = env.world.cast()
    assert kind[len(kind) // 2] == vfm.HIT_WALL and dist[len(kind) // 2] == pytest.approx(1.5 - 1.351, abs=1e-6)
    env.world.set_pose(np.array([1.3, 0.0]), -math.pi / 2)
    _, kind, _, _ = env.world.cast()
    assert kind[len(kind) // 2] == vfm.HIT_OBSTACLE
    env.world.set_pose(np.array([1.0, -0.8]), -math.pi / 2)
    _, kind, _, _ = env.world.cast()
    assert kind[len(kind) // 2] == vfm.HIT_TARGET
    env.close()


def test_walls_and_target_in_the_map(empty_cfg):
    env = make_env(empty_cfg, xy=(1.3, 0.0), yaw=0.0, target=(-1.0, -1.0))
    r, c = env.maps.to_px(np.array([1.505, 0.0]))  # just inside the wall
    assert env.maps.seg[r, c] == vfm.OBSTACLE
    env.close()
    env = make_env(empty_cfg, xy=(0.0, 0.0), yaw=0.0, target=(0.2, 0.0))
    assert env.found
    r, c = env.maps.to_px(np.array([0.18, 0.0]))
    assert env.maps.seg[r, c] == vfm.TARGET
    env.close()


def test_seen_pixels_are_never_erased(empty_cfg):
    env = make_env(empty_cfg)
    before = env.maps.seg.copy()
    # A scan whose rays all stop at the sensor sees nothing new; it must not forget anything.
    n = empty_cfg.sensor_rays
    env.maps.integrate_scan(np.zeros(n), np.zeros(n, int), env.world.ray_offsets,
                            np.array([vfm.SENSOR_OFFSET_M, 0.0]), 0.0)
    assert (env.maps.seg[before > 0] == before[before > 0]).all()
    env.close()


def test_vfm_counts_action_steps_not_scans(empty_cfg):
    env = make_env(empty_cfg)
    assert env.maps.vfm.max() == 1
    # Several scans within one action count once.
    for _ in range(3):
        env.scan()
    new, reseen = env.maps.end_action()
    assert new == 0 and reseen.size > 700 and (reseen == 2).all()
    assert env.maps.vfm.max() == 2
    env.close()


def test_vfm_counts_per_action_when_standing_still(empty_cfg):
    env = make_env(empty_cfg)
    seen = env.maps.vfm > 0
    for k in range(2, 5):
        _, _, _, _, info = env.step(vfm.LOCAL_CENTRE_PX * vfm.LOCAL_PX + vfm.LOCAL_CENTRE_PX)
        assert info["no_movement"]
        assert (env.maps.vfm[seen] == k).all()
    env.close()


def test_local_state_is_heading_up_and_robot_centred(empty_cfg):
    for yaw in (0.0, 1.0, -2.5, math.pi):
        env = make_env(empty_cfg, yaw=yaw)
        ahead = np.array([math.cos(yaw), math.sin(yaw)]) * 0.2
        obs = env.observation()
        assert obs[0, vfm.LOCAL_CENTRE_PX - 26, vfm.LOCAL_CENTRE_PX] == vfm.OVERHEAD_LEVELS[vfm.FLOOR]
        r, c = env.maps.to_px(ahead)
        assert env.maps.seg[r, c] == vfm.FLOOR
        # behind the robot nothing is known
        assert obs[0, vfm.LOCAL_CENTRE_PX + 30, vfm.LOCAL_CENTRE_PX] == 0.0
        assert obs[0, vfm.LOCAL_CENTRE_PX, vfm.LOCAL_CENTRE_PX] == vfm.OVERHEAD_LEVELS[vfm.ROBOT_CODE]
        assert env.state.overhead[vfm.LOCAL_CENTRE_PX, vfm.LOCAL_CENTRE_PX] == vfm.ROBOT_CODE
        assert obs[1, vfm.LOCAL_CENTRE_PX, vfm.LOCAL_CENTRE_PX] == 1.0
        env.close()


def test_distance_channel_grows_away_and_routes_around_obstacles(empty_cfg):
    env = make_env(empty_cfg, obstacles=[(0.2, 0.0)])
    dist = env.observation()[-1]
    c = vfm.LOCAL_CENTRE_PX
    assert dist[c, c] == 0.0
    assert abs(dist[c, c + 38] - 38 / vfm.PIXELS_PER_M) < 0.02  # free straight line to the right
    # Behind the cube the geodesic distance exceeds the straight-line one.
    behind = dist[c - 45, c]
    assert behind > 45 / vfm.PIXELS_PER_M + 0.05
    env.close()


def test_an_empty_planning_window_gets_the_closed_form_field_which_is_the_searched_one(empty_cfg):
    from skimage.graph import MCP_Geometric
    size = 2 * vfm.PLAN_HALF_PX + 1
    for start in [(size // 2, size // 2), (0, 7), (size - 1, 40)]:
        searched, _ = MCP_Geometric(np.ones((size, size)), fully_connected=True).find_costs([start])
        closed = vfm.octile_distance(size, start)
        assert np.allclose(closed, searched, rtol=1e-12, atol=0)
        # what the distance channel keeps of it (metres, float16) is bit for bit the same
        assert np.array_equal((closed / vfm.PIXELS_PER_M).astype(np.float16),
                              (searched / vfm.PIXELS_PER_M).astype(np.float16))
    # The env takes the closed form exactly where nothing known blocks its window, and searches otherwise.
    env = make_env(empty_cfg)
    assert not env.maps.plan.blocked.any()
    assert np.array_equal(env.maps.plan.costs, vfm.octile_distance(size, env.maps.plan.start))
    env.close()
    env = make_env(empty_cfg, obstacles=[(0.2, 0.0)])
    assert env.maps.plan.blocked.any()
    assert np.array_equal(env.maps.plan.costs, vfm.plan_distances(env.maps.plan.blocked, *env.maps.plan.start))
    env.close()


def test_observation_channels_per_method():
    for method, channels in (("sam-vfm-sig", 4), ("sam", 3), ("st-com", 4)):
        cfg = vfm.load_config(None, method)
        env = vfm.VfmEnv(cfg)
        obs, _ = env.reset(seed=1)
        assert obs.shape == (channels, 128, 128) and obs.dtype == np.float32
        env.close()


def test_sensor_rays_never_hit_the_robot_itself(empty_cfg):
    # The sensor sits inside the robot's hull; in this pose (met in seed-1 room 8) Bullet reported 45
    # of 91 rays as hits at distance 0 on the robot's own body: phantom obstacles under the robot,
    # which trapped it inside its own configuration space for 270 commands.
    env = make_env(empty_cfg)
    env.world.set_pose(np.array([1.433590610265596, -0.504665460192397]), -1.5707557438135806)
    dist, kind, _, _ = env.world.cast()
    assert not (kind == vfm.HIT_OBSTACLE).any()  # an empty room: only walls can be hit
    env.world.set_pose(np.array([1.45, -0.5]), 0.0)  # the hull inside the wall
    assert env.world.collides()  # contacts still see the robot
    env.close()
