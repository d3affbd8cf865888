"""Shifted worlds: named changes of the world over a profile, evaluated on the same rooms as the base
world; every record names its world and no table row mixes two."""
import json
from pathlib import Path

import pytest

import vfm

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.toml"
CPU = ROOT / "configs" / "cpu.toml"


@pytest.mark.parametrize("name", list(vfm.SHIFTS))
def test_each_shift_is_a_valid_config_that_draws_its_rooms(name):
    for profile, method in ((SMOKE, "rand"), (CPU, "sam-vfm-sig"), (None, "frontier")):
        base = vfm.load_config(profile, method)
        cfg = vfm.load_config(profile, method, {"shift": name})
        assert cfg.shift == name and vfm.load_config(profile, method, {"shift": "none"}) == base
        for field, value in vfm.SHIFTS[name].items():
            assert getattr(cfg, field) == value
        # the budget follows the room's area: 500 commands in 9 m^2
        assert cfg.command_budget == round(base.command_budget * (cfg.room_size_m / base.room_size_m) ** 2)
        # only the world changed
        assert {f for f in vars(base) if getattr(base, f) != getattr(cfg, f)} <= {
            "shift", "command_budget", *vfm.SHIFTS[name]}
    cfg = vfm.load_config(SMOKE, "rand", {"shift": name})
    for i in range(6):
        room = vfm.sample_room(cfg, 9, i)
        if cfg.layout != vfm.HOUSE:  # (the house draws its own cubes, room by room: tests/test_worlds.py)
            assert cfg.obstacles_min <= len(room.obstacles) <= cfg.obstacles_max
        assert (abs(room.obstacles) < cfg.room_size_m / 2).all() and (abs(room.robot_xy) < cfg.room_size_m / 2).all()


def test_the_paper_budget_becomes_2000_commands_in_the_6m_room_and_a_shift_is_idempotent(tmp_path):
    cfg = vfm.load_config(None, "sam", {"shift": "room-6m"})
    assert (cfg.room_size_m, cfg.obstacles_max, cfg.command_budget) == (6.0, 80, 2000)
    saved = tmp_path / "config.toml"  # a shifted run's resolved config, loaded again, is the same config
    saved.write_text(vfm.config_to_toml(cfg))
    assert vfm.load_config(saved, "sam", run_config=True) == cfg
    assert vfm.load_config(None, "sam", {"shift": "room-6m", "command_budget": 77}).command_budget == 77  # --set wins
    with pytest.raises(vfm.KitError, match="config field 'shift' = 'moon'|unknown shift 'moon'"):
        vfm.load_config(None, "sam", {"shift": "moon"})


def test_records_name_their_world_and_two_worlds_never_share_a_row(tmp_path):
    for name in ("dense", "short-sensor"):
        assert vfm.main(["eval", "-m", "rand", "-c", str(SMOKE), "--set", f"shift={name}", "-n", "2",
                         "-o", str(tmp_path / name)]) == 0
    assert vfm.main(["eval", "-m", "rand", "-c", str(SMOKE), "-n", "2", "-o", str(tmp_path / "base")]) == 0
    dense = [json.loads(l) for l in (tmp_path / "dense" / "episodes.jsonl").read_text().splitlines()]
    assert [r["shift"] for r in dense] == ["dense", "dense"]
    assert "shift" not in (tmp_path / "base" / "episodes.jsonl").read_text()  # the base world's records as before
    by_row, _ = vfm.load_runs([tmp_path / "base", tmp_path / "dense", tmp_path / "short-sensor"])
    assert {k: len(v) for k, v in by_row.items()} == {"rand": 2, "rand@dense": 2, "rand@short-sensor": 2}
    with pytest.raises(vfm.KitError, match="is in both"):  # the same world twice is still refused
        vfm.load_runs([tmp_path / "dense", tmp_path / "dense" / "episodes.jsonl"])


def test_the_shifts_command_plays_a_finished_run_in_each_world_and_tables_them(tmp_path, capsys):
    base = tmp_path / "art"
    for method in ("rand", "frontier"):
        assert vfm.main(["eval", "-m", method, "-c", str(SMOKE), "-n", "3", "-s", "9",
                         "-o", str(base / f"{method}-seed9")]) == 0
    out = tmp_path / "shifts"
    args = ["shifts", "--from", str(base), "-o", str(out), "-n", "2", "--shift", "dense", "--shift", "room-4.5m",
            "--workers", "1"]
    assert vfm.main(args) == 0
    cfg = (out / "room-4.5m" / "frontier" / "config.toml").read_text()
    assert "room_size_m = 4.5" in cfg and "command_budget = 90" in cfg  # smoke's 40 x 2.25
    recs = vfm.parse_records(out / "dense" / "rand" / "episodes.jsonl")
    assert [(r["shift"], r["episode"]) for r in recs] == [("dense", 0), ("dense", 1)]
    table = (out / "shifts.md").read_text()
    assert "| method | base | dense | room-4.5m |" in table
    assert table.count("| RAND |") == 5 and table.count("| FRONTIER |") == 5  # 5 tables, one row each
    base_rows = [l for l in (out / "shifts.csv").read_text().splitlines() if l.startswith("base,")]
    assert [l.split(",")[1:3] for l in base_rows] == [["rand", "2"], ["frontier", "2"]]  # rooms 0-1 of 3
    assert (out / "shifts.png").stat().st_size > 10_000
    before = (out / "dense" / "rand" / "episodes.jsonl").read_bytes()
    assert vfm.main(args) == 0  # a rerun resumes: nothing is played again
    assert (out / "dense" / "rand" / "episodes.jsonl").read_bytes() == before
    capsys.readouterr()
    assert vfm.main([*args[:-4], "--shift", "moon"]) == 2
    assert "unknown shift 'moon'" in capsys.readouterr().err
