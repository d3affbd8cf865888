"""Worlds of your own: a plan file (an interior of any rectangle, boxes of any shape, optional fixed spawns) and the
seeded house (rooms behind doorways off a corridor), played as the square rooms are; a broken plan is one line."""
import json
import textwrap
from pathlib import Path

import numpy as np
import pytest

import vfm

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.toml"
HALL = ROOT / "configs" / "plans" / "hall.toml"


def plan(folder: Path, text: str, name: str = "plan.toml") -> Path:
    path = folder / name
    path.write_text(textwrap.dedent(text))
    return path


def test_the_example_plan_is_a_2_by_5_m_world_whose_maps_and_size_follow_its_interior():
    cfg = vfm.load_config(SMOKE, "rand", {"layout": str(HALL)})
    assert vfm.interior_half(cfg) == (1.0, 2.5) and cfg.layout_sha256 == vfm.file_digest(HALL)
    maps = vfm.Maps(cfg)
    assert maps.room_px == 256 * 640  # size(G): every pixel inside the outer walls, the boxes' included
    r0, r1, c0, c1 = maps.room_span
    assert (r1 - r0, c1 - c0) == (640, 256)
    for i in range(20):  # the fixed start; the target drawn in the free space the robot reaches
        room = vfm.sample_room(cfg, 1, i)
        assert room.robot_xy.tolist() == [0.0, -2.0] and room.robot_yaw == pytest.approx(np.pi / 2)
        assert len(room.boxes) == 3 and len(room.obstacles) == 0
        assert (np.abs(room.target) < [1.0, 2.5]).all() and np.hypot(*(room.target - room.robot_xy)) >= 0.5
    assert 'layout = "' not in vfm.config_to_toml(vfm.load_config(SMOKE, "rand"))  # (older configs stay as they are)


def test_rand_frontier_and_a_learned_model_play_the_plan_and_say_which_world_it_was(tmp_path):
    for method, more in (("rand", []), ("frontier", []),
                         ("sam-vfm-sig", ["--checkpoint", str(ROOT / "artifacts/models/sam-vfm-sig-t1000.pt")])):
        out = tmp_path / method
        assert vfm.main(["eval", "-m", method, "-c", str(ROOT / "configs" / "cpu.toml"), "--set", f"layout={HALL}",
                         "-s", "1", "-n", "2", "--budget", "30", "-o", str(out), *more]) == 0
        assert len((out / "episodes.jsonl").read_text().splitlines()) == 2
        assert json.loads((out / "source.json").read_text())["layout"] == {"file": str(HALL),
                                                                          "sha256": vfm.file_digest(HALL)}
        assert f'layout_sha256 = "{vfm.file_digest(HALL)}"' in (out / "config.toml").read_text()
    gif = tmp_path / "hall.gif"
    assert vfm.main(["render", "-m", "frontier", "-c", str(SMOKE), "--set", f"layout={HALL}", "-s", "1",
                     "--max-frames", "4", "-o", str(gif)]) == 0 and gif.stat().st_size > 0


BROKEN = {  # a plan's mistake -> the words of its one line
    "interior_m = [2.0, 5.0]\ncolour = 'red'\n": "unknown key 'colour'",
    "interior_m = [2.0, 50.0]\n": "must lie in [1, 20] m a side",
    "interior_m = [2.0]\n": "interior_m must be two numbers",
    "interior_m = [2.0, 5.0]\n[[box]]\ncentre_m = [0.9, 0.0]\nhalf_m = [0.2, 0.2]\n": "box 0 (centre_m [0.9, 0.0]",
    "interior_m = [2.0, 5.0]\n[[box]]\ncentre_m = [0.0, 0.0]\nsize_m = [0.2, 0.2]\n": "box 0: unknown key 'size_m'",
    "interior_m = [2.0, 5.0]\n[robot]\nxy_m = [0.0, 0.0]\n[target]\nxy_m = [0.05, 0.0]\n": "overlap",
    "interior_m = [2.0, 5.0]\n[[box]]\ncentre_m = [0.0, -1.0]\nhalf_m = [0.2, 0.2]\n[robot]\nxy_m = [0.0, -1.0]\n":
        "the robot at [0.0, -1.0] overlaps a wall or a box",
    "interior_m = [2.0, 5.0]\n[[box]]\ncentre_m = [0.0, 0.0]\nhalf_m = [1.0, 0.03]\n[robot]\nxy_m = [0.0, -2.0]\n"
    "[target]\nxy_m = [0.0, 2.0]\n": "cannot be reached from the robot",
    "interior_m = [1.0, 5.0]\n[[box]]\ncentre_m = [0.0, -2.0]\nhalf_m = [0.5, 0.03]\n[robot]\nxy_m = [0.0, -2.27]\n":
        "no target within reach of the robot",  # (shut in a strip where no point lies 0.5 m from it)
}


@pytest.mark.parametrize("text", list(BROKEN), ids=range(len(BROKEN)))
def test_a_broken_plan_is_one_line_naming_its_key_box_or_spawn_and_nothing_is_written(text, tmp_path, capsys):
    path = plan(tmp_path, text)
    assert vfm.main(["eval", "-m", "rand", "-c", str(SMOKE), "--set", f"layout={path}", "-n", "1",
                     "-o", str(tmp_path / "e")]) == 2
    said = capsys.readouterr().err.strip().splitlines()
    assert len(said) == 1 and BROKEN[text] in said[0], said
    assert not (tmp_path / "e").exists()


def test_a_plan_rules_alone_and_a_changed_plan_is_refused_on_resume(tmp_path, capsys):
    for more, words in (({"shift": "dense"}, "a plan file is its own world"),
                        ({"layout": "house"}, "the house is a 6 x 6 m plan"),
                        ({"layout": "hall"}, "must be 'house' or path/to/plan.toml"),
                        ({"layout_sha256": "0" * 64}, "layout_sha256 is the kit's record")):
        with pytest.raises(vfm.KitError, match=words):
            vfm.load_config(SMOKE, "rand", {"layout": str(HALL), **more})
    path = plan(tmp_path, HALL.read_text())
    argv = ["eval", "-m", "rand", "-c", str(SMOKE), "--set", f"layout={path}", "-s", "1", "--budget", "6",
            "-o", str(tmp_path / "e")]
    assert vfm.main(argv + ["-n", "1"]) == 0
    path.write_text(path.read_text() + "# moved nothing\n")
    vfm.floor_plan.cache_clear()
    capsys.readouterr()
    assert vfm.main(argv + ["-n", "2"]) == 2
    assert f"{path} changed since {tmp_path / 'e' / 'config.toml'} recorded it" in capsys.readouterr().err


def test_a_house_room_is_a_function_of_its_seed_and_index_with_rooms_behind_doorways_and_the_target_in_reach():
    cfg = vfm.load_config(None, "sam-vfm-sig", {"shift": "house"})
    assert (cfg.layout, cfg.room_size_m, cfg.command_budget) == ("house", 6.0, 2000)  # the budget scales with area
    a, b, other = vfm.sample_room(cfg, 1, 3), vfm.sample_room(cfg, 1, 3), vfm.sample_room(cfg, 1, 4)
    assert all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("boxes", "obstacles", "target", "robot_xy"))
    assert not np.array_equal(a.boxes, other.boxes)
    for i in range(50):  # what the generator promises, on seed 1 (the rooms it was looked at on)
        rng = np.random.default_rng(np.random.SeedSequence([1, i, vfm.ROOM_STREAM]))
        walls, rooms = vfm.house_walls(rng, 6.0)
        sides = np.array([(x1 - x0, y1 - y0) for x0, y0, x1, y1 in rooms])
        assert 4 <= len(rooms) <= 6 and (sides >= 1.5 - 1e-9).all() and (sides <= 3.0 + 1e-9).all()
        room = vfm.sample_room(cfg, 1, i)
        assert np.array_equal(room.boxes, walls)
        solid = np.vstack([room.boxes, np.column_stack([room.obstacles, np.full((len(room.obstacles), 2), 0.05)])])
        assert vfm.Reach((3.0, 3.0), solid, room.robot_xy)(room.target, cfg.target_size_m / 2)
        assert np.hypot(*(room.target - room.robot_xy)) >= cfg.min_target_distance_m
    assert vfm.Maps(cfg).n == vfm.Maps(vfm.load_config(None, "sam-vfm-sig", {"shift": "room-6m"})).n  # the same maps


def test_every_doorway_of_a_house_is_at_least_0_3_m_wide():
    for i in range(50):
        walls, _ = vfm.house_walls(np.random.default_rng(np.random.SeedSequence([1, i, vfm.ROOM_STREAM])), 6.0)
        for axis in (0, 1):  # walls on one line, sorted along it: the gaps between them are the doorways
            along = walls[np.isclose(walls[:, 2 + axis], vfm.HOUSE_WALL_M / 2)]  # thin across `axis`
            for at in np.unique(np.round(along[:, axis], 9)):
                line = along[np.isclose(along[:, axis], at)]
                ends = sorted((c - h, c + h) for c, h in zip(line[:, 1 - axis], line[:, 3 - axis]))
                gaps = [b0 - a1 for (_, a1), (b0, _) in zip(ends[:-1], ends[1:]) if b0 - a1 > 1e-9]
                assert all(g >= 0.3 for g in gaps), (i, axis, at, gaps)


def test_bench_times_the_env_in_a_world_of_your_own(capsys):
    assert vfm.main(["bench", "--json", "--steps", "10", "--timed-updates", "0", "--set", f"layout={HALL}"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["env_sets"] == [f"layout={HALL}"] and data["env_sam_step_ms"] > 0 and data["env_stcom_step_ms"] > 0


def test_a_fixed_target_keeps_a_drawn_robot_min_target_distance_m_away(tmp_path):
    path = plan(tmp_path, "interior_m = [1.0, 2.0]\n[target]\nxy_m = [0.0, 0.0]\n")
    cfg = vfm.load_config(SMOKE, "rand", {"layout": str(path)})
    for i in range(20):
        room = vfm.sample_room(cfg, 1, i)
        assert room.target.tolist() == [0.0, 0.0] and np.hypot(*room.robot_xy) >= cfg.min_target_distance_m


def test_gym_make_takes_a_plan_through_its_overrides():
    import gymnasium as gym
    env = gym.make(vfm.ENV_ID, method="rand", config=str(SMOKE), overrides={"layout": str(HALL)})
    obs, _ = env.reset(seed=1)
    assert obs.shape[1:] == (128, 128) and env.unwrapped.maps.room_px == 256 * 640
    mask = env.unwrapped.action_mask()
    env.step(int(np.flatnonzero(mask)[0]))
    env.close()
