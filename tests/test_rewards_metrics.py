"""Rewards against hand-computed values; GRER / CE / PE on a tiny synthetic map."""
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

import vfm
from conftest import local_action, make_env


def test_sigmoid_penalty_hand_computed():
    got = vfm.revisit_penalty("sigmoid", np.array([2, 3], np.uint16), 147456)
    assert got == pytest.approx(2 / (1 + math.exp(-2)) + 2 / (1 + math.exp(-3)))


def test_incremental_penalty_in_its_three_readings_and_none():
    f = np.array([2, 3, 5])
    assert vfm.revisit_penalty("incremental-sum", f, 100) == pytest.approx(10.0)  # the text: no divisor
    assert vfm.revisit_penalty("incremental", f, 100) == pytest.approx(0.10)  # the formula: / size(G)
    # The authors' code: mean of f over every pixel seen in the action (new pixels count f = 1).
    assert vfm.revisit_penalty("incremental-mean", f, 100, new_px=5) == pytest.approx((10 + 5) / 8)
    assert vfm.revisit_penalty("incremental-mean", np.zeros(0), 100, new_px=0) == 0.0  # theirs was 0/0
    assert vfm.revisit_penalty("none", np.array([2, 3, 5]), 100) == 0.0
    assert vfm.revisit_penalty("sigmoid", np.zeros(0), 100) == 0.0


def test_step_reward_cases():
    sig = vfm.load_config(None, "sam-vfm-sig")
    inc = vfm.load_config(None, "sam-vfm")
    sam = vfm.load_config(None, "sam")
    counts, moved = np.array([2, 2, 4]), vfm.Motion(moved_m=0.3)
    assert vfm.step_reward(sig, moved, 10, counts, 147456) == pytest.approx(
        10 - 2 * 2 / (1 + math.exp(-2)) - 2 / (1 + math.exp(-4)))
    # The sam-vfm preset reads the incremental penalty as the text does: sum of f, unscaled.
    assert vfm.step_reward(inc, moved, 10, counts, 147456) == pytest.approx(10 - 8)
    literal = dataclasses.replace(inc, penalty="incremental")
    assert vfm.step_reward(literal, moved, 10, counts, 147456) == pytest.approx(10 - 8 / 147456)
    assert vfm.step_reward(sam, moved, 10, counts, 147456) == 10.0
    # A collision or no movement replaces the step's reward, whatever was seen; an idle command only
    # with idle_is_no_movement (not the paper's).
    assert vfm.step_reward(sig, vfm.Motion(moved_m=0.3, collided=True), 5000, counts, 147456) == -15000.0
    assert vfm.step_reward(sig, vfm.Motion(moved_m=0.004, turned_deg=0.9), 5000, counts, 147456) == -15000.0
    assert vfm.step_reward(sig, vfm.Motion(turned_deg=1.5), 5000, counts, 147456) > 0  # a turn is a movement
    assert vfm.step_reward(sig, moved, 5, counts, 147456, idle=True) == vfm.step_reward(sig, moved, 5, counts, 147456)
    assert vfm.step_reward(dataclasses.replace(sig, idle_is_no_movement=True), moved, 5, counts, 147456,
                           idle=True) == -15000.0


def test_env_reward_matches_vfm_change():
    cfg = vfm.load_config(None, "sam-vfm-sig")
    env = vfm.VfmEnv(cfg)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(40):
        before = env.maps.vfm.copy()
        _, reward, term, trunc, info = env.step(vfm.random_policy(env, rng))
        after = env.maps.vfm
        new = int(((before == 0) & (after > 0)).sum())
        reseen = after[(before > 0) & (after > before)]
        assert info["new_px"] == new and info["reseen_px"] == reseen.size
        if info["collided"] or info["no_movement"]:
            assert reward == -15000.0
        else:
            assert reward == pytest.approx(new - np.sum(2 / (1 + np.exp(-reseen.astype(float)))))
            checked += 1
        assert math.isfinite(reward)
        if term or trunc:
            env.reset()
    assert checked > 5
    env.close()


@pytest.mark.parametrize("method", ["sam-vfm", "sam", "st-com"])
def test_rewards_always_finite(method):
    env = vfm.VfmEnv(vfm.load_config(None, method))
    env.reset(seed=4)
    rng = np.random.default_rng(1)
    for _ in range(25):
        _, reward, term, trunc, _ = env.step(vfm.random_policy(env, rng))
        assert math.isfinite(reward)
        if term or trunc:
            env.reset()
    env.close()


def test_metrics_on_a_tiny_map():
    vfm_room = np.array([[0, 1, 2], [3, 0, 1]], np.uint16)
    m = vfm.episode_metrics(vfm_room, commands=2, distance_m=0.5)
    assert m["explored_px"] == 4
    assert m["grer"] == pytest.approx((0 + 1 + 2 + 0) / 4)
    assert m["ce"] == pytest.approx(2.0)
    assert m["pe"] is None  # distance <= 1 m is excluded from PE
    m = vfm.episode_metrics(vfm_room, commands=4, distance_m=2.0)
    assert m["ce"] == pytest.approx(1.0) and m["pe"] == pytest.approx(2.0)
    assert vfm.episode_metrics(np.zeros((2, 2), np.uint16), 1, 0.0)["grer"] == 0.0


def test_summary_pe_both_ways_and_failures():
    recs = [dict(method="rand", seed=9, episode=i, found=f, failed=not f, commands=c, explored_px=100,
                 distance_m=d, grer=g, ce=100 / c, pe=(100 / d if d > 1 else None))
            for i, (f, c, d, g) in enumerate([(True, 10, 2.0, 1.0), (True, 20, 0.5, 2.0), (False, 500, 4.0, 3.0)])]
    s = vfm.summarize(recs)
    assert s["failures"] == 1 and s["episodes"] == 3
    assert s["grer"]["mean"] == pytest.approx(2.0) and s["grer"]["std"] == pytest.approx(np.std([1, 2, 3]))
    assert s["pe"]["mean"] == pytest.approx((50 + 25) / 2)  # the paper's text: over valid episodes
    assert s["pe_sum_over_n"] == pytest.approx((50 + 25) / 3)  # the paper's tables: sum / N


def test_episode_record_is_consistent(empty_cfg):
    env = make_env(empty_cfg, target=(1.3, 1.3))
    _, _, _, _, info = env.step(vfm.LOCAL_CENTRE_PX * vfm.LOCAL_PX + vfm.LOCAL_CENTRE_PX - 30)
    rec = env.record()
    assert rec["commands"] == 1 and rec["explored_px"] == int((env.maps.vfm[env.maps.room] > 0).sum())
    assert rec["ce"] == pytest.approx(rec["explored_px"] / rec["commands"])
    env.close()


def test_stuck_streak_is_the_longest_run_of_commands_that_went_nowhere(empty_cfg):
    env = make_env(empty_cfg)
    here = vfm.LOCAL_CENTRE_PX * vfm.LOCAL_PX + vfm.LOCAL_CENTRE_PX  # the robot's own pixel: no motion
    for a in [here, here, here, here - 30, here, here]:  # three in place, a move, two in place
        env.step(a)
    assert env.record()["stuck_streak"] == 3
    recs = [env.record(), {**env.record(), "episode": 1, "stuck_streak": 5}]
    assert vfm.summarize(recs)["stuck"] == {"longest": 5, "runs": 0, "n": 2}  # a run metric, as barren
    recs[1]["stuck_streak"] = vfm.GATE_MAX_STREAK  # a loop the gate stops on
    assert vfm.summarize(recs)["stuck"] == {"longest": vfm.GATE_MAX_STREAK, "runs": 1, "n": 2}
    env.close()


def test_a_loop_over_explored_floor_is_one_long_barren_run_and_no_stuck_run(empty_cfg):
    """Back and forth over the same 0.3 m of floor: every command moves, and after the first laps none
    marks BARREN_NEW_PX new pixels, so the barren run grows while the stuck run stays 0."""
    env = make_env(empty_cfg)
    back = local_action(-0.3, 0.0)  # turn round and drive 0.3 m, again and again
    new_px = [env.step(back)[4]["new_px"] for _ in range(24)]
    rec = env.record()
    assert rec["stuck_streak"] == 0 and not rec["found"] and rec["distance_m"] > 24 * 0.2  # (0.3 m less a radius)
    assert max(new_px[4:]) < vfm.BARREN_NEW_PX and rec["barren_streak"] >= 20
    summary = vfm.summarize([rec, {**rec, "episode": 1, "barren_streak": vfm.BARREN_RUN_COMMANDS}])
    assert summary["barren"] == {"longest": vfm.BARREN_RUN_COMMANDS, "runs": 1, "n": 2}
    env.close()


def test_records_without_stuck_streak_still_read(tmp_path):
    # The authors' file and runs made before the fields existed lack them: summaries say None.
    path = tmp_path / "old.jsonl"
    path.write_text(json.dumps(dict(method="rand", seed=9, episode=0, found=True, failed=False, commands=3,
                                    explored_px=100, distance_m=2.0, grer=0.5)) + "\n")
    recs = vfm.parse_records(path)
    assert vfm.summarize(recs)["stuck"] == vfm.summarize(recs)["barren"] == {"longest": None, "runs": None, "n": 0}
    path.write_text(path.read_text().replace('"grer": 0.5', '"grer": 0.5, "stuck_streak": -1'))
    with pytest.raises(vfm.KitError, match="stuck_streak"):
        vfm.parse_records(path)


@pytest.mark.parametrize("idle_fix", [False, True])
def test_a_turn_back_that_sees_nothing_new_is_idle(idle_fix):
    """A turn on the spot that sees new floor is rewarded as before. Turning back to face what was
    already seen goes nowhere and re-sees only the rays' fringe: with idle_is_no_movement (the cpu
    profile) it gets the no-movement penalty, as the stuck metric counts it; with the paper's reward
    only its (small) revisit penalty, which made staring at a corner the cheapest command."""
    cfg = vfm.load_config(None, "sam-vfm-sig", {"obstacles_min": 0, "obstacles_max": 0,
                                                 "idle_is_no_movement": idle_fix})
    env = make_env(cfg)
    _, reward, _, _, info = env.step(local_action(0.0, 0.04))  # 90 degrees right, on the spot
    assert info["new_px"] >= vfm.IDLE_NEW_PX and not info["idle"] and reward > 0
    _, reward, _, _, info = env.step(local_action(0.0, -0.04))  # and back
    assert info["idle"] and not info["no_movement"] and info["new_px"] < vfm.IDLE_NEW_PX
    if idle_fix:
        assert reward == -15000.0
    else:
        assert -15000.0 < reward < 0
    env.close()


def test_the_cpu_profile_counts_idle_turns_and_the_paper_does_not():
    configs = Path(__file__).parents[1] / "configs"
    assert vfm.load_config(configs / "cpu.toml", "sam").idle_is_no_movement
    assert not vfm.load_config(configs / "paper.toml", "sam").idle_is_no_movement
