"""The FRONTIER baseline really reaches frontiers; --workers gives the same records as one worker."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

import vfm
from conftest import make_env

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.toml"


def test_frontier_explores_an_empty_room_beyond_90_percent():
    cfg = vfm.load_config(None, "frontier", {"obstacles_min": 0, "obstacles_max": 0})
    env = make_env(cfg, xy=(0.3, -0.2), yaw=0.5, target=(10.0, 10.0))  # a target it can never see
    policy, rng = vfm.FrontierPolicy(), np.random.default_rng(0)
    coverage, bad = 0.0, 0
    for _ in range(cfg.command_budget):
        _, _, terminated, truncated, info = env.step(policy(env, rng))
        bad += info["collided"] or info["no_movement"]
        coverage = float((env.maps.vfm[env.maps.room] > 0).mean())
        if coverage > 0.9 or truncated:
            break
    assert coverage > 0.9 and env.commands < cfg.command_budget
    assert bad <= 2
    env.close()


def test_frontier_goes_to_the_nearest_frontier_by_path():
    cfg = vfm.load_config(None, "frontier", {"obstacles_min": 0, "obstacles_max": 0})
    env = make_env(cfg, xy=(0.0, 0.0), yaw=0.0, target=(10.0, 10.0))
    policy = vfm.FrontierPolicy()
    front = policy.frontier(env.maps)
    assert front.any() and not (front & (env.maps.seg != vfm.FLOOR)).any()
    action = policy(env, np.random.default_rng(0))
    goal_xy = env.maps.to_world(np.array([policy.goal[0]]), np.array([policy.goal[1]]))[0]
    rows, cols = np.nonzero(front)
    d = np.hypot(*(env.maps.to_world(rows, cols) - env.world.xy).T)
    d = d[d >= vfm.FRONTIER_MIN_GOAL_M]
    # in open space path distance is straight-line distance: the goal is (one of) the nearest
    assert np.hypot(*(goal_xy - env.world.xy)) <= d.min() + 2 / vfm.PIXELS_PER_M
    assert env.action_mask()[action]
    env.close()


def test_workers_give_the_same_records(tmp_path):
    args = ["eval", "-m", "frontier", "-n", "3", "-s", "4", "--budget", "25"]
    assert vfm.main(args + ["-o", str(tmp_path / "one")]) == 0
    assert vfm.main(args + ["-o", str(tmp_path / "two"), "--workers", "2"]) == 0
    assert (tmp_path / "one" / "episodes.jsonl").read_bytes() == (tmp_path / "two" / "episodes.jsonl").read_bytes()


def test_paper_tables_evaluates_what_it_can_and_names_the_rest(tmp_path, capfd):
    """As a user types it (its own process, two workers), then again in this process into a fresh folder."""
    art = tmp_path / "artifacts"
    train_dir = tmp_path / "train"
    assert vfm.main(["train", "-m", "sam-vfm-sig", "-c", str(SMOKE), "-o", str(train_dir), "--updates", "3"]) == 0
    (art / "models").mkdir(parents=True)
    (art / "models" / "sam-vfm-sig-t1000.pt").write_bytes((train_dir / "model.pt").read_bytes())
    p = subprocess.run([sys.executable, str(ROOT / "vfm.py"), "paper-tables", "--out", str(art), "--episodes", "2",
                        "--budget", "15", "--workers", "2", "--config", str(SMOKE)],
                       capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    for method in ("sam-vfm", "sam", "st-com"):
        assert f"left out {method}: no {art / 'models' / (method + '-tK.pt')}" in p.stderr
    md = (art / "tables.md").read_text()
    for method in ("SAM-VFM-SIG", "RAND", "FRONTIER"):
        assert f"| {method} | 1 | 2 |" in md
    assert "| SAM | " not in md
    assert (art / "figure-4-1.png").stat().st_size > 10_000
    recs = [json.loads(l) for l in (art / "frontier-seed9" / "episodes.jsonl").read_text().splitlines()]
    assert [r["episode"] for r in recs] == [0, 1] and all(r["seed"] == 9 for r in recs)
    # A fresh evaluation of the same models into another folder gives the same episodes, byte for byte.
    fresh = tmp_path / "fresh"
    assert vfm.main(["paper-tables", "--out", str(fresh), "--episodes", "2", "--budget", "15", "--workers", "1",
                     "--config", str(SMOKE), "--models", str(art / "models")]) == 0
    for method in ("sam-vfm-sig", "rand"):
        run = f"{method}-seed9/episodes.jsonl"
        assert (fresh / run).read_bytes() == (art / run).read_bytes()
    capfd.readouterr()
    assert vfm.main(["paper-tables", "--out", str(fresh), "--models", str(tmp_path / "nowhere")]) == 2
    err = capfd.readouterr().err
    assert "--models: no folder" in err and "Traceback" not in err


def test_frontier_drops_a_goal_that_showed_nothing_new_and_plays_the_committed_room(monkeypatch):
    """Room 4 of seed 9: one trip of FRONTIER's reveals nothing new, so it drops that goal's disk of pixels and
    plays on to the very record the shipped run committed (the path no other test takes)."""
    cfg = vfm.config_from_toml((ROOT / "artifacts/frontier-seed9/config.toml").read_text(), "the shipped FRONTIER")
    committed = [json.loads(l) for l in (ROOT / "artifacts/frontier-seed9/episodes.jsonl").read_text().splitlines()]
    dropped, offsets = [], vfm._disk_offsets
    monkeypatch.setattr(vfm, "_disk_offsets", lambda r: dropped.append(r) or offsets(r))
    env = vfm.VfmEnv(cfg)
    try:
        assert vfm.run_episode(env, vfm.FrontierPolicy(), 9, 4) == committed[4]
    finally:
        env.close()
    assert dropped == [vfm.FRONTIER_BLACKLIST_PX]
