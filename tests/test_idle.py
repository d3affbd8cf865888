"""No command that changes nothing: the idle mask (Deviations 23). A command the plan says ends
within STUCK_MOVE_M of its start and whose scans cannot reveal IDLE_NEW_PX never-seen room pixels is
not a valid action; a command that was idle from the very same pose with the same plan is not either."""
import math

import numpy as np
import pytest

import vfm
from conftest import local_action, make_env


def clone(env: vfm.VfmEnv) -> vfm.VfmEnv:
    """A second env in the same room, pose and maps: a command run there leaves `env` as it was."""
    twin = vfm.VfmEnv(env.cfg)
    twin.reset(seed=0, options={"room": env.room})
    for name in ("seg", "cspace", "vfm"):
        getattr(twin.maps, name)[...] = getattr(env.maps, name)
    twin.world.set_pose(env.world.xy, env.world.yaw)
    twin.refresh()
    return twin


def explored_corner(cfg: vfm.Config, xy=(-1.434, 1.434), yaw=math.radians(-45)) -> vfm.VfmEnv:
    """The corner of the sam-vfm-sig-t1001 loop: both walls known, every room pixel seen once."""
    env = make_env(cfg, xy=xy, yaw=yaw)
    half = cfg.room_size_m / 2
    along = np.linspace(-half, half, 800)
    env.maps.mark_contact(np.concatenate([np.stack([np.full_like(along, -half), along], 1),
                                          np.stack([along, np.full_like(along, half)], 1)]))
    env.maps.seg[env.maps.room & (env.maps.seg == vfm.UNKNOWN)] = vfm.FLOOR
    env.maps.vfm[env.maps.room] = np.maximum(env.maps.vfm[env.maps.room], 1)
    env.refresh()
    return env


LOOP_PIXELS = (60 * vfm.LOCAL_PX + 57, 60 * vfm.LOCAL_PX + 71)  # 4 px ahead, 7 px left / right: +-60 degrees


def corner_loop_cases(cfg: vfm.Config) -> list[tuple[int, float]]:
    """(pixel, heading) pairs, headings every 10 degrees, where the earlier masks allowed one of the
    loop's pixels in the explored corner and running it was idle."""
    old_cfg = vfm.Config(**{**vars(cfg), "mask_idle": False})
    cases = []
    for deg in range(0, 360, 10):
        old = explored_corner(old_cfg, yaw=math.radians(deg))
        for action in LOOP_PIXELS:
            if old.action_mask()[action]:
                twin = clone(old)
                _, _, _, _, info = twin.step(action)
                twin.close()
                if info["idle"]:
                    cases.append((action, math.radians(deg)))
        old.close()
    return cases


def test_the_corner_loop_turns_are_not_actions(empty_cfg):
    """sam-vfm-sig-t1001 alternated pixels 7737 and 7751 (turns of +60 and -60 degrees on the spot)
    100 times in an explored corner, each seeing nothing new. Where the earlier masks allowed such a
    turn and it was idle, the idle mask does not allow it, and commands that leave the corner remain."""
    cases = corner_loop_cases(empty_cfg)
    assert len(cases) >= 3
    for action, yaw in cases:
        env = explored_corner(empty_cfg, yaw=yaw)
        assert not env.action_mask()[action] and env.action_mask().any() and env.mask_fallbacks == 0
        env.close()


def test_an_idle_command_is_masked_once_it_was_idle_from_the_same_pose(empty_cfg):
    """Back on a pose (to float rounding) from which a command was idle, with the same plan, the
    command is masked even where the bound alone would allow it."""
    action, yaw = corner_loop_cases(empty_cfg)[0]
    env = explored_corner(vfm.Config(**{**vars(empty_cfg), "mask_idle": False}), yaw=yaw)
    start, xy = vfm.pose_key(env.world.xy, env.world.yaw), env.world.xy.copy()
    env.step(action)
    assert action in env.idle.seen[start]
    env.cfg = vfm.Config(**{**vars(env.cfg), "mask_idle": True})
    env.world.set_pose(xy, yaw + 1e-12)  # where a turn there and back lands
    env.refresh()
    valid = vfm.valid_actions(env.state.overhead, env.state.reachable).reshape(-1)
    assert env.idle.seen_idle(env.maps, env.world.xy, env.world.yaw, valid, env.cfg)[action]
    env.close()


def place(env: vfm.VfmEnv, xy: np.ndarray, yaw: float) -> None:
    """Put the robot at a pose with the maps it has (replanned), as if it had arrived there."""
    env.world.set_pose(xy, yaw)
    env.refresh()


def random_poses(cfg: vfm.Config, rooms: int, walk: int, rng: np.random.Generator):
    """Poses in partly explored rooms (seed 3): where a random walk stands, and after every walk
    step two teleports, one into a corner of the room, one against a wall, all clear of obstacles."""
    env = vfm.VfmEnv(cfg)
    edge = cfg.room_size_m / 2 - vfm.ROBOT_RADIUS_M - 0.003
    for room in range(rooms):
        env.reset(seed=3, options={"episode": room})
        for _ in range(walk):
            yield env
            here = (env.world.xy.copy(), env.world.yaw)
            for xy in (rng.choice([-1, 1], 2) * edge, np.array([rng.uniform(-edge, edge), rng.choice([-1, 1]) * edge])):
                if vfm._square_distance(xy[None], env.room.obstacles, cfg.obstacle_size_m / 2).min(initial=9) > 0.1:
                    place(env, xy, rng.uniform(-math.pi, math.pi))
                    yield env
            place(env, *here)
            _, _, term, trunc, _ = env.step(vfm.random_policy(env, rng))
            if term or trunc:
                break
    env.close()


def test_a_masked_idle_command_is_idle_and_the_nearest_allowed_one_rarely_is():
    """Over >= 1000 poses, corners and wall faces included: every command the bound masked and that
    was run from a copy of the pose went nowhere and saw < IDLE_NEW_PX new pixels (the mask is
    never wrong), and the command a greedy policy that prefers the nearest pixel picks (the riskiest
    choice: turns on the spot) was idle far less often than without the mask."""
    cfg = vfm.load_config(None, "sam-vfm-sig", {"obstacles_max": 12})
    rng = np.random.default_rng(0)
    poses = masked_runs = nearest_idle = nearest_runs = 0
    for env in random_poses(cfg, rooms=20, walk=20, rng=rng):
        poses += 1
        valid = vfm.valid_actions(env.state.overhead, env.state.reachable).reshape(-1)
        mask = env.action_mask()
        assert not (mask & ~valid).any()
        idle = np.flatnonzero(valid & ~mask)  # what the idle mask took away
        if poses % 4 == 0 and idle.size:
            twin = clone(env)
            _, _, _, _, info = twin.step(int(rng.choice(idle)))
            twin.close()
            assert info["idle"], (env.room, env.world.xy, env.world.yaw)
            masked_runs += 1
        if poses % 4 == 1:
            allowed = np.flatnonzero(mask)
            twin = clone(env)
            _, _, _, _, info = twin.step(int(allowed[np.argmin(vfm.LOCAL_GOAL_M.reshape(-1)[allowed])]))
            twin.close()
            nearest_idle += info["idle"]
            nearest_runs += 1
    assert poses >= 1000 and masked_runs >= 60
    assert nearest_idle <= 0.1 * nearest_runs, (nearest_idle, nearest_runs)


def test_goals_left_unplanned_by_their_path_cost_change_no_idle_pixel(monkeypatch):
    """short_plans skips a goal whose path cost proves it travels STUCK_MOVE_M (so it is not idle):
    over corner and wall poses, idle_pixels is the same with every goal planned, each skipped goal's
    full plan does travel that far, and the planned ones travel what they did."""
    cfg = vfm.load_config(None, "sam-vfm-sig", {"obstacles_max": 12})
    real, skipped, poses = vfm.Plan.short_plans, [], 0

    def every_goal_planned(self, xy, yaw, goals, shorter_than_m=math.inf):
        quick, _ = real(self, xy, yaw, goals, shorter_than_m)
        travel, legs = real(self, xy, yaw, goals)
        assert (travel[np.isinf(quick)] >= shorter_than_m).all()
        assert np.array_equal(travel[np.isfinite(quick)], quick[np.isfinite(quick)])
        skipped.append(int(np.isinf(quick).sum()))
        return travel, legs

    for env in random_poses(cfg, rooms=8, walk=10, rng=np.random.default_rng(1)):
        xy, yaw = env.world.xy, env.world.yaw
        valid = vfm.valid_actions(env.state.overhead, env.state.reachable).reshape(-1)
        quick = vfm.idle_pixels(env.maps, xy, yaw, valid, cfg)
        with monkeypatch.context() as m:
            m.setattr(vfm.Plan, "short_plans", every_goal_planned)
            assert np.array_equal(vfm.idle_pixels(env.maps, xy, yaw, valid, cfg), quick)
        poses += 1
    assert poses >= 150 and sum(skipped) >= 100, (poses, sum(skipped))


def test_a_greedy_policy_cannot_loop_on_idle_commands_in_a_corner(empty_cfg):
    """The nearest allowed pixel, every time, from an explored corner: the robot leaves it."""
    env = explored_corner(vfm.load_config(None, "sam-vfm-sig", {"obstacles_min": 0, "obstacles_max": 0}))
    for _ in range(40):
        allowed = np.flatnonzero(env.action_mask())
        env.step(int(allowed[np.argmin(vfm.LOCAL_GOAL_M.reshape(-1)[allowed])]))
    assert env.stuck_streak < 10 and env.mask_fallbacks == 0
    env.close()


def steering_cfg(**over) -> vfm.Config:
    return vfm.load_config(None, "st-com", {"obstacles_min": 0, "obstacles_max": 0, **over})


def test_steering_at_a_known_wall_keeps_only_headings_that_move():
    """st-com-t1001 stood 37 commands near a wall: no heading's 0.25 m drive was free, so every one
    was allowed again, and headings 0 and 17 bumped at once 31 times. Now only headings that can move
    STUCK_MOVE_M before the configuration space stay (or whose turn could reveal enough)."""
    env = make_env(steering_cfg(), xy=(1.2, 0.0), yaw=0.0)
    env.maps.cspace[...] = True
    rows, cols = env.maps.to_px(env.world.xy + np.array([-0.1, 0.0]) * np.linspace(0, 1, 30)[:, None])
    env.maps.cspace[rows, cols] = False  # a free corridor behind the robot, 10 cm long
    env.maps.vfm[env.maps.room] = np.maximum(env.maps.vfm[env.maps.room], 1)  # nothing left to see
    env._mask = None
    mask = env.action_mask()
    assert mask[9] and mask.sum() <= 3 and env.mask_fallbacks == 0  # straight back, and its neighbours at most
    old = steering_cfg(mask_idle=False)
    env.cfg = old
    env._mask = None
    assert env.action_mask().all()  # the earlier fallback: every heading
    env.close()


def test_steering_boxed_in_with_nothing_to_see_falls_back_and_counts_it():
    env = make_env(steering_cfg())
    env.maps.cspace[...] = True
    env.maps.vfm[env.maps.room] = np.maximum(env.maps.vfm[env.maps.room], 1)
    env._mask = None
    assert env.action_mask().all() and env.mask_fallbacks == 1
    env.close()


def test_steering_boxed_in_keeps_the_turns_that_can_reveal():
    env = make_env(steering_cfg())  # facing +x: what lies behind is unseen
    env.maps.cspace[...] = True
    mask = env.action_mask()
    assert mask[9] and not mask[0] and env.mask_fallbacks == 0
    env.close()


def test_with_the_mask_off_episodes_are_those_of_earlier_versions():
    """mask_idle = false: the valid actions are exactly valid_actions() (and the steering mask)."""
    cfg = vfm.load_config(None, "sam-vfm-sig", {"mask_idle": False})
    env = vfm.VfmEnv(cfg)
    env.reset(seed=3, options={"episode": 0})
    rng = np.random.default_rng(1)
    for _ in range(30):
        assert np.array_equal(env.action_mask(), vfm.valid_actions(env.state.overhead, env.state.reachable).reshape(-1))
        env.step(vfm.random_policy(env, rng))
    env.close()


def test_the_reveal_bound_counts_what_a_turn_on_the_spot_sees(empty_cfg):
    """In an empty room at reset the robot has seen its 90-degree cone: a turn of 180 degrees can
    reveal hundreds of pixels, no turn at all next to none, and the bound is never below the truth."""
    env = make_env(empty_cfg)
    u = vfm.unseen_near(env.maps, env.world.xy, env.world.yaw, env.cfg)
    counts = vfm.reveal_bounds(u, np.array([0.0, math.pi / 2, -math.pi]), np.zeros(3), env.cfg)
    assert counts[0] < vfm.IDLE_NEW_PX and counts[1] > 300 and counts[2] > counts[1]
    for action, bound in ((local_action(0.0, -0.03), counts[1]), (local_action(-0.03, 0.0), counts[2])):
        twin = clone(env)
        _, _, _, _, info = twin.step(action)
        twin.close()
        assert info["new_px"] <= bound
    env.close()


CORNER_PLAN = """interior_m = [1.0, 1.0]
[[box]]  # a thin interior wall 0.11 m in front of the robot, which stands 0.11 m from the outer wall
centre_m = [0.0, -0.2]
half_m = [0.5, 0.03]
[robot]
xy_m = [0.39, -0.06]
yaw_deg = -90.0
[target]
xy_m = [-0.3, 0.3]
"""


def turns_in_a_corner(tmp_path, spot_memory: bool) -> list[bool]:
    """Twelve allowed turns on the spot (goal pixels 3-6 cm away, 10-35 degrees off), alternating sides, facing a
    thin wall in a corner: whether each was idle."""
    (tmp_path / "corner.toml").write_text(CORNER_PLAN)
    over = {"layout": str(tmp_path / "corner.toml"), "idle_spot_memory": spot_memory}
    env = vfm.VfmEnv(vfm.load_config(vfm.CONFIG_DIR / "cpu.toml", "sam-vfm-sig", over))
    env.reset(seed=1, options={"episode": 0})
    turn, near = np.degrees(np.abs(vfm.LOCAL_TURN_RAD.reshape(-1))), vfm.LOCAL_GOAL_M.reshape(-1)
    turns = np.flatnonzero((near > 0.03) & (near < 0.06) & (turn > 10) & (turn < 35))
    idle = []
    for k in range(12):
        allowed = turns[env.action_mask()[turns]]
        _, _, _, _, info = env.step(int(allowed[k % len(allowed)] if k % 2 else allowed[-1 - k % len(allowed)]))
        assert info["moved_m"] < vfm.STUCK_MOVE_M
        idle.append(info["idle"])
    env.close()
    return idle


def test_behind_a_thin_wall_a_spot_remembers_what_its_scans_had_in_reach(tmp_path):
    """The house's defect: the unseen pixels just behind a known thin wall's face lie within a hit's reach, so the
    bound keeps letting turns through that see nothing; with idle_spot_memory, after one idle turn on a spot what
    its scans had in reach there is not counted again, and every turn the mask then allows sees something new."""
    assert sum(turns_in_a_corner(tmp_path, False)) >= 3
    assert turns_in_a_corner(tmp_path, True) == [False, True] + [False] * 10
    house = vfm.load_config(vfm.CONFIG_DIR / "cpu.toml", "sam-vfm-sig", {"shift": "house"})
    assert house.idle_spot_memory and "idle_spot_memory = true" in vfm.config_to_toml(house)
    assert "idle_spot_memory" not in vfm.config_to_toml(vfm.load_config(vfm.CONFIG_DIR / "cpu.toml", "sam-vfm-sig"))
