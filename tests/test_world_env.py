"""World generation, determinism and the Gymnasium API."""
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import vfm


def test_spawns_never_overlap_over_200_rooms():
    cfg = vfm.load_config(None, "rand")
    world = vfm.World(cfg)
    half, size = cfg.room_size_m / 2, cfg.obstacle_size_m
    counts = []
    for i in range(200):
        room = vfm.sample_room(cfg, 9, i)
        obs = room.obstacles
        counts.append(len(obs))
        assert cfg.obstacles_min <= len(obs) <= cfg.obstacles_max
        # obstacles: inside the room, apart from each other and from the walls by the gap
        assert (np.abs(obs) + size / 2 <= half - cfg.obstacle_gap_m + 1e-9).all()
        if len(obs) > 1:
            gap = np.abs(obs[:, None] - obs[None]).max(-1) + np.eye(len(obs)) * 9
            assert gap.min() >= size + cfg.obstacle_gap_m - 1e-9
        # robot: clear of every obstacle by its radius, inside the walls
        assert vfm._square_distance(room.robot_xy[None], obs, size / 2).min() > vfm.ROBOT_RADIUS_M
        assert (np.abs(room.robot_xy) < half - vfm.ROBOT_RADIUS_M).all()
        # target: not inside an obstacle, out of sensor reach at spawn
        assert vfm._square_distance(room.target[None], obs, size / 2).min() > cfg.target_size_m / 2
        assert np.hypot(*(room.target - room.robot_xy)) >= cfg.min_target_distance_m
        # and PyBullet agrees: no contact at spawn
        world.load(room)
        assert not world.collides()
    world.close()
    assert min(counts) <= 3 and max(counts) >= 18  # the whole 1..20 range is used


def test_room_depends_only_on_seed_and_index():
    cfg = vfm.load_config(None, "rand")
    a, b = vfm.sample_room(cfg, 9, 17), vfm.sample_room(cfg, 9, 17)
    assert np.array_equal(a.obstacles, b.obstacles) and np.array_equal(a.target, b.target)
    c = vfm.sample_room(cfg, 10, 17)
    assert not np.array_equal(a.robot_xy, c.robot_xy)
    # every method sees the same rooms
    other = vfm.load_config(None, "st-com")
    d = vfm.sample_room(other, 9, 17)
    assert np.array_equal(a.obstacles, d.obstacles) and a.robot_yaw == d.robot_yaw


def test_same_seed_same_episode():
    cfg = vfm.load_config(None, "rand", {"command_budget": 40})
    env = vfm.VfmEnv(cfg)
    r1 = vfm.run_episode(env, vfm.random_policy, 9, 3)
    r2 = vfm.run_episode(env, vfm.random_policy, 9, 3)
    env.close()
    env2 = vfm.VfmEnv(cfg)
    r3 = vfm.run_episode(env2, vfm.random_policy, 9, 3)
    env2.close()
    assert r1 == r2 == r3


def test_two_envs_in_one_process_are_independent():
    cfg = vfm.load_config(None, "rand", {"command_budget": 30})
    a, b = vfm.VfmEnv(cfg), vfm.VfmEnv(cfg)
    assert a.world.client._client != b.world.client._client
    ra = vfm.run_episode(a, vfm.random_policy, 9, 1)
    b.reset(seed=9, options={"episode": 5})  # b's scene differs; a's next episode must not notice
    ra2 = vfm.run_episode(a, vfm.random_policy, 9, 1)
    assert ra == ra2
    a.close()
    b.close()


@pytest.mark.parametrize("method", ["sam-vfm-sig", "st-com", "sam"])
def test_gymnasium_check_env(method):
    env = vfm.VfmEnv(vfm.load_config(None, method))
    check_env(env, skip_render_check=True)
    assert env.action_space.n == (16384 if method != "st-com" else 18)
    env.close()


def test_budget_truncates_and_counts_as_failure():
    cfg = vfm.load_config(None, "rand", {"command_budget": 3, "obstacles_min": 0, "obstacles_max": 0})
    env = vfm.VfmEnv(cfg)
    env.reset(seed=0)
    truncated = False
    for _ in range(3):
        _, _, terminated, truncated, info = env.step(vfm.LOCAL_CENTRE_PX * vfm.LOCAL_PX + vfm.LOCAL_CENTRE_PX)
    assert truncated and not terminated
    rec = info["episode_record"]
    assert rec["failed"] and not rec["found"] and rec["commands"] == 3
    with pytest.raises(RuntimeError):
        env.step(0)
    env.close()


def test_paper_config_file_holds_the_defaults():
    from pathlib import Path
    cfg = vfm.load_config(Path(__file__).parents[1] / "configs" / "paper.toml", "sam-vfm-sig")
    assert cfg == vfm.Config()
