"""The scale study: profiles that change one axis of a base profile, reproduce for a subset of methods,
the FLOP count behind the compute axis, and the study's tables and figure."""
import csv
import dataclasses
import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

import vfm
from conftest import ONE_AT_A_TIME, run_in
from test_code_files import penalty_file

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.toml"
CPU = ROOT / "configs" / "cpu.toml"
SCALE_ARGS = ["--config", str(SMOKE), "--episodes", "2", "--workers", "1", "--updates", "3", "--budget", "12"]


def changed_fields(a: vfm.Config, b: vfm.Config) -> set[str]:
    da, db = dataclasses.asdict(a), dataclasses.asdict(b)
    return {k for k in da if da[k] != db[k]}


@pytest.mark.parametrize("method", vfm.SCALE_METHODS)
def test_each_scale_point_is_the_cpu_profile_with_one_axis_changed(method):
    cpu = vfm.load_config(CPU, method)
    s1 = vfm.load_config(ROOT / "configs" / "scale-s1.toml", method)
    s2 = vfm.load_config(ROOT / "configs" / "scale-s2.toml", method)
    assert changed_fields(cpu, s1) <= {"net_width", "net_input_px", "train_seeds"}
    assert (s1.net_width, s1.net_input_px, s1.total_updates, s1.train_seeds) == (32, 64, 2000, 3)
    assert changed_fields(cpu, s2) <= {"total_updates", "target_update", "eps_steps", "select_every", "train_seeds"}
    # the schedules scaled as the cpu profile scales them: 8 target syncs, epsilon at its floor after a quarter
    assert s2.total_updates // s2.target_update == cpu.total_updates // cpu.target_update == 8
    assert s2.eps_steps / s2.total_updates == cpu.eps_steps / cpu.total_updates == 0.25
    assert (s2.total_updates, s2.select_every, s2.train_seeds) == (8000, 4000, 3)


def test_a_profile_reads_its_base_first_and_its_own_lines_over_it(tmp_path):
    (tmp_path / "a.toml").write_text('base = "b.toml"\nnet_width = 12\n[sam]\nlr = 0.002\n')
    (tmp_path / "b.toml").write_text('net_width = 24\nnet_input_px = 64\n[sam]\nlr = 0.003\nmomentum = 0.8\n')
    cfg = vfm.load_config(tmp_path / "a.toml", "sam")
    assert (cfg.net_width, cfg.net_input_px, cfg.lr, cfg.momentum) == (12, 64, 0.002, 0.8)
    assert vfm.load_config(tmp_path / "a.toml", "sam-vfm").lr == vfm.Config().lr  # [sam] is sam's alone
    # the resolved config saved beside a run holds every field: no base line, the same config
    saved = tmp_path / "run.toml"
    saved.write_text(vfm.config_to_toml(cfg))
    assert "base" not in saved.read_text() and vfm.load_config(saved, "sam", run_config=True) == cfg


@pytest.mark.parametrize("files, message", [
    ({"a.toml": 'base = "missing.toml"\n'}, "config file not found: {d}/missing.toml (the base of {d}/a.toml)"),
    ({"a.toml": 'base = "b.toml"\n', "b.toml": 'base = "a.toml"\n'}, "base profiles name each other in a circle"),
    ({"a.toml": "base = 3\n"}, "base must be a path to a profile, got 3"),
    ({"a.toml": 'base = "b.toml"\n', "b.toml": "net_widht = 8\n"}, "config file {d}/b.toml: unknown field 'net_widht'"),
    ({"a.toml": 'base = "b.toml"\n', "b.toml": 'net_width = "wide"\n'},
     "config file {d}/b.toml: config field 'net_width' = 'wide': expected int"),
    ({"a.toml": '[sam]\nlr = "fast"\n'}, "config file {d}/a.toml [sam]: config field 'lr' = 'fast': expected float"),
])
def test_a_bad_line_in_a_profile_or_its_base_is_one_clear_line(tmp_path, capsys, files, message):
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    assert vfm.main(["train", "-m", "sam", "-c", str(tmp_path / "a.toml"), "-o", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message.format(d=tmp_path) in err
    assert not (tmp_path / "run").exists()


def test_update_flops_counts_a_whole_batch_update():
    cfg = vfm.load_config(SMOKE, "sam-vfm-sig")
    learner = vfm.Learner(cfg, torch.device("cpu"))
    replay = vfm.fill_replay(cfg, 2 * cfg.batch_size, room_seed=0)
    counter = FlopCounterMode(display=False)
    with counter:  # the real update, at the profile's batch and precision
        learner.update(replay, replay.sample(np.random.default_rng(0), cfg.batch_size))
    assert vfm.update_flops(cfg) == counter.get_total_flops() > 0
    # S1's design: ~16x the cpu profile's FLOPs per update (twice the width, twice the input side)
    ratio = vfm.update_flops(vfm.load_config(ROOT / "configs" / "scale-s1.toml", "sam")) / vfm.update_flops(
        vfm.load_config(CPU, "sam"))
    assert 15 < ratio < 17


@pytest.fixture(scope="module")
def points(smoke_run) -> Path:
    """Two smoke points in one folder: S0, the shared smoke reproduce (every method, 2 training runs each),
    and S1, the three methods at twice the width (1 run each), as `reproduce --methods` makes it: two
    methods first, the third later into the same folder (a point that takes more than one session); one
    stage at a time, as S0 (side by side writes the same bytes: test_reproduce)."""
    s1 = ["reproduce", *SCALE_ARGS, "--out", "s1", "--work", "w1", "--set", "train_seeds=1", "--set", "net_width=16",
          *ONE_AT_A_TIME]
    assert run_in(smoke_run, [*s1, "--methods", "sam,sam-vfm-sig"]) == 0
    (smoke_run / "s1-first-tables.md").write_text((smoke_run / "s1" / "tables.md").read_text())
    assert run_in(smoke_run, [*s1, "--methods", "sam-vfm"]) == 0
    return smoke_run


def test_reproduce_with_methods_trains_and_evaluates_only_those(points):
    s1 = points / "s1"
    assert sorted(p.name for p in s1.glob("*-seed9")) == ["sam-seed9", "sam-vfm-seed9", "sam-vfm-sig-seed9"]
    assert sorted(p.stem for p in (s1 / "models").glob("*.pt")) == ["sam-t1000", "sam-vfm-sig-t1000", "sam-vfm-t1000"]
    stages = json.loads((s1 / "report.json").read_text())["stages"]
    assert [n for n in stages if n.startswith("eval")] == ["eval sam-vfm-sig", "eval sam-vfm", "eval sam"]
    assert not any("st-com" in n or "frontier" in n or "rand" in n for n in stages)
    assert set(json.loads((s1 / "report.json").read_text())["config_sha256"]) == set(vfm.SCALE_METHODS)
    tables = (s1 / "tables.md").read_text()
    assert "| ST-COM |" not in tables and "not checked: no runs for ST-COM" in tables


def test_a_method_added_to_a_point_later_is_tabled_with_those_before_it(points):
    s1 = points / "s1"
    first = (points / "s1-first-tables.md").read_text()
    assert "| SAM-VFM |" not in first and "| SAM |" in first and "| SAM-VFM-SIG |" in first
    tables = (s1 / "tables.md").read_text()
    assert all(f"| {row} |" in tables for row in ("SAM-VFM-SIG", "SAM-VFM", "SAM"))
    stages = json.loads((s1 / "report.json").read_text())["stages"]
    assert stages["tables"]["needs"] == ["eval sam-vfm-sig", "eval sam-vfm", "eval sam"]
    assert stages["curves"]["needs"] == ["train sam-vfm-sig-t1000", "train sam-vfm-t1000", "train sam-t1000"]


def test_an_unknown_method_is_refused_before_anything_is_written(tmp_path, capsys):
    assert run_in(tmp_path, ["reproduce", *SCALE_ARGS, "--out", "o", "--methods", "sam,sam-vfm-sgi"]) == 2
    assert "--methods: unknown method 'sam-vfm-sgi'" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_the_scale_study_tables_every_point_against_its_training_compute(points, capsys):
    out = points / "study"
    args = ["scale", "-p", "S0=art", "-p", "S1=s1", "-p", "S2=s2", "-o", "study", "--paper-profile", str(CPU)]
    assert run_in(points, args) == 0
    md = (out / "scale.md").read_text()
    s0, s1 = vfm.load_point("S0", points / "art", 9), vfm.load_point("S1", points / "s1", 9)
    cpu = vfm.load_config(CPU, "sam-vfm-sig")
    share = {p.name: vfm.update_flops(p.train_cfg) * p.train_cfg.total_updates / (vfm.update_flops(cpu) * 2000)
             for p in (s0, s1)}
    assert "| S1 | `s1` | net_width 8 -> 16 |" in md and "| S2 | `s2` | not run yet |" in md
    assert "| S0 (every point) | RAND | 1 | 2 |" in md  # the base's baseline rows stand for every point
    rows = list(csv.DictReader(io.StringIO((out / "scale.csv").read_text())))
    assert len(rows) == 2 * 3 * 3 and {r["point"] for r in rows} == {"S0", "S1"}
    for p in (s0, s1):  # every number is the paired comparison of that point's own records
        for r in (r for r in rows if r["point"] == p.name):
            c = vfm.compare(p.records[r["a"]], p.records[r["b"]], r["metric"])
            assert float(r["diff"]) == pytest.approx(c["diff"], rel=1e-5) and r["verdict"] == c["verdict"]
            assert int(r["runs"]) == (2 if p.name == "S0" else 1)
            assert float(r["compute_share"]) == pytest.approx(share[p.name], rel=1e-5)
    assert share["S1"] > share["S0"]  # twice the width costs more per update
    cells = {r.split(" | ")[0]: r.split(" | ")[1:3] for r in md.splitlines() if r.startswith("| GRER: ")}
    assert all(not at_s0.endswith("(1 run: rooms only)") and at_s1.endswith("(1 run: rooms only)")
               for at_s0, at_s1 in cells.values()) and len(cells) == 3  # one run is an anecdote: the table says so
    assert vfm.ROOMS_ONLY_NOTE in md  # and says what the mark means
    assert md.count("no gate run") == 2 * 3 + 3  # the smoke profile has no gate; every training run is listed
    assert (out / "claims-vs-scale.png").stat().st_size > 10_000
    labels = {p.name: vfm.point_label(p.name, vfm.scale_comparisons(p)) for p in (s0, s1)}
    assert labels == {"S0": "S0", "S1": "S1 (1 run)"}  # the plot names the anecdote too


def test_a_point_whose_evaluation_has_not_finished_is_not_tabled_as_a_result(points, tmp_path):
    half = tmp_path / "s1"
    shutil.copytree(points / "s1", half)
    report = json.loads((half / "report.json").read_text())
    report["stages"]["eval sam"] = {"done": False, "seconds": 0.0}  # the ledger while `eval sam` first plays
    (half / "report.json").write_text(json.dumps(report))
    p = vfm.load_point("S1", half, 9)
    assert p.missing == ["sam"] and set(p.records) == {"sam-vfm-sig", "sam-vfm"}
    base = vfm.load_point("S0", points / "art", 9)
    md = vfm.scale_markdown([base, p], {"S0": 1e-4, "S1": 2e-4}, {"S0": 1e9, "S1": 2e9},
                            {"S0": vfm.scale_comparisons(base), "S1": vfm.scale_comparisons(p)}, "note")
    assert "(not evaluated yet: sam)" in md and "| S1 | SAM |" not in md
    assert "| GRER: SAM-VFM-SIG - SAM | " in md and md.count("| GRER: SAM-VFM-SIG - SAM-VFM | ") == 1


def test_a_point_without_a_ledger_counts_an_evaluation_finished_when_its_summary_counts_every_record(points, tmp_path):
    """A folder no reproduce wrote (a paper-tables output, eval runs laid out by hand) has no ledger: an
    evaluation is finished when its summary.json, written once every room is played, counts all its
    records; one stopped before its summary, or extended past it and stopped, is not a result."""
    bare = tmp_path / "s1"
    shutil.copytree(points / "s1", bare)
    (bare / "report.json").unlink()
    assert vfm.load_point("S1", bare, 9).missing == []
    (bare / "sam-seed9" / "summary.json").unlink()  # stopped before its last room
    sam_vfm = bare / "sam-vfm-seed9" / "episodes.jsonl"
    last = json.loads(sam_vfm.read_text().splitlines()[-1])
    with open(sam_vfm, "a") as fh:  # extended by one room, then stopped
        fh.write(json.dumps({**last, "episode": last["episode"] + 1}) + "\n")
    p = vfm.load_point("S1", bare, 9)
    assert p.missing == ["sam-vfm", "sam"] and set(p.records) == {"sam-vfm-sig"}


def test_the_health_table_says_which_rooms_each_gate_played(points, tmp_path):
    """Points gated at different times may have played different rooms of seed 1: each row names its span."""
    gated = tmp_path / "s1"
    shutil.copytree(points / "s1", gated)
    files = vfm.PipelineFiles(gated, tmp_path / "work")
    cfgs = vfm.method_configs(SMOKE, {"command_budget": 12, "gate_episodes": 2, "net_width": 16}, ("sam",))
    (gate,) = vfm.gate_stages(cfgs, files, 1, {"sam": [files.model("sam", 1000)]})
    vfm.run_stage(gate.kind, gate.args)
    rows = vfm._health_table([vfm.load_point("S1", gated, 9)])
    assert [r for r in rows if "| sam-t1000 |" in r][0].split(" | ")[6] == "2 (1-2)"  # smoke: select_episodes = 1
    assert all(r.endswith("no gate run |") for r in rows[2:] if "| sam-t1000 |" not in r)


def test_scale_over_a_point_whose_config_names_code_needs_allow_code(points, tmp_path, capsys, monkeypatch):
    """`scale` reads each point's training config: a penalty file one of them names runs only with --allow-code."""
    point, marker, penalty = tmp_path / "s1", tmp_path / "marker", penalty_file(tmp_path)
    monkeypatch.setenv("VFM_TEST_MARKER", str(marker))
    shutil.copytree(points / "s1", point)
    files = vfm.Artifacts(point)
    config = files.training(files.model("sam-vfm-sig", 1000)).config
    assert 'penalty = "sigmoid"\n' in config.read_text()
    config.write_text(config.read_text().replace('penalty = "sigmoid"\n', f'penalty = "{penalty}:tanh_half"\n'
                                                 f'penalty_sha256 = "{vfm.file_digest(penalty)}"\n'))
    vfm.penalty_function.cache_clear()
    args = ["scale", "-p", f"S0={points / 'art'}", "-p", f"S1={point}", "-o", str(tmp_path / "study"),
            "--paper-profile", str(CPU)]
    capsys.readouterr()
    assert vfm.main(args) == 2 and "--allow-code" in capsys.readouterr().err.strip().splitlines()[-1]
    assert not marker.exists() and not (tmp_path / "study").exists()
    assert vfm.main(args + ["--allow-code"]) == 0 and (tmp_path / "study" / "scale.md").is_file()


@pytest.mark.parametrize("args, message", [
    (["-p", "S0"], "--point 'S0' is not NAME=DIR"),
    (["-p", "S0=art", "-p", "S0=s1"], "two points share a name"),
    (["-p", "S0=nowhere"], "the base point nowhere holds no"),
])
def test_bad_scale_points_are_one_line(points, capsys, args, message):
    capsys.readouterr()
    assert run_in(points, ["scale", *args, "-o", "bad", "--paper-profile", str(CPU)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err and not (points / "bad").exists()


def test_a_model_that_does_not_fit_is_pointed_to_the_profiles_that_build_its_network():
    meta = {name: vfm.net_meta(vfm.load_config(ROOT / "configs" / f"{name}.toml", "sam")) for name in ("cpu", "scale-s1")}
    # scale-s2 builds the cpu profile's network too, and is its base's variant: naming cpu.toml says it
    assert vfm.profile_hint(meta["cpu"]) == "; pass --config configs/cpu.toml"
    # S1 has cpu-w32's width and input but the cpu profile's leaky head (head_leak 0.01): only its own fits
    assert vfm.profile_hint(meta["scale-s1"]) == "; pass --config configs/scale-s1.toml"


def test_a_damaged_ledger_of_a_point_is_one_clear_error(tmp_path):
    """`scale` reads each point's ledger as `reproduce` does: a damaged one is named, not taken for none."""
    (tmp_path / "report.json").write_text("{not json")
    with pytest.raises(vfm.KitError, match="report.json is damaged"):
        vfm.load_point("S1", tmp_path, 9)
