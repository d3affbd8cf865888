"""The reproduce pipeline on the smoke profile, its resumption, and the Docker image's recipe."""
import dataclasses
import json
import re
import shutil
import time
from pathlib import Path

import pytest

import vfm
from conftest import ONE_AT_A_TIME, SMOKE_ARGS, run_in, same_files_but_clocks, train_log_without_clock

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.toml"
RUNS = [f"{m}-t{k}" for m in vfm.LEARNED_METHODS for k in (1000, 1001)]  # two training runs per method


def test_reproduce_writes_everything_and_a_rerun_skips_finished_stages(smoke_run, capsys):
    out, work = smoke_run / "art", smoke_run / "work"
    assert sorted(p.stem for p in (out / "models").glob("*.pt")) == sorted(RUNS)
    for m in vfm.METHODS:
        lines = [json.loads(l) for l in (out / f"{m}-seed9" / "episodes.jsonl").read_text().splitlines()]
        seeds = [1000, 1000, 1001, 1001] if m in vfm.LEARNED_METHODS else [None, None]
        assert [r["train_seed"] for r in lines] == seeds
        assert (out / "gifs" / f"{m}.gif").stat().st_size > 1000
    for name in ("tables.md", "tables.csv", "figure-4-1.png", "training-curves.png"):
        assert (out / name).stat().st_size > 100
    for run in RUNS:  # the training logs ship with the artifacts, identical to the run's
        assert (out / "training" / run / "train.jsonl").read_bytes() == (work / run / "train.jsonl").read_bytes()
    report = json.loads((out / "report.json").read_text())
    assert all(s["done"] for s in report["stages"].values()) and len(report["stages"]) == 8 + 6 + 1 + 6 + 1
    assert list(report["stages"])[:2] == ["train sam-vfm-sig-t1000", "train sam-vfm-sig-t1001"]
    assert report["packages"]["torch"].startswith("2.13.0") and set(report["config_sha256"]) == set(vfm.METHODS)
    assert report["packages"]["numba"] == "0.68.1" and report["packages"]["llvmlite"] == "0.50.0"  # the planner's compiler
    assert "ray" not in report
    wall = report["wall_seconds"]  # the run's wall-clock time and each phase's
    assert set(wall) == {"total", "train", "eval", "outputs"} and 0 < wall["train"] < wall["total"]
    assert report["machine"]["train_threads"] == [1] and report["machine"]["cores_used"] == 1
    assert report["machine"]["cpu_capability"] == vfm.torch.backends.cpu.get_cpu_capability()
    [machine] = report["machines"]  # one machine finished every stage
    assert sorted(machine["stages"]) == sorted(report["stages"]) and machine["machine"]["cores_used"] == 1
    tables = (out / "tables.md").read_bytes()
    capsys.readouterr()
    t = time.perf_counter()
    assert run_in(smoke_run, SMOKE_ARGS + ONE_AT_A_TIME) == 0
    assert time.perf_counter() - t < 20
    assert capsys.readouterr().err.count("[done]") == len(report["stages"])
    assert (out / "tables.md").read_bytes() == tables


def test_a_finished_training_stage_keeps_its_records_and_drops_what_only_a_resume_needs(smoke_run, capsys):
    run = smoke_run / "work" / "sam-t1000"
    assert (run / "model.pt").is_file() and not (run / "checkpoint.pt").exists()
    mark = json.loads(vfm.TrainingRun(run).finished.read_text())
    assert mark["dropped"][0] == "checkpoint.pt" and mark["kept"] == ["models/u000003.pt"]
    assert sorted(p.name for p in (run / "models").glob("*.pt")) == ["u000003.pt"]  # the validated one
    # training into it again would start over and overwrite its records: refused, nothing touched
    log = (run / "train.jsonl").read_bytes()
    capsys.readouterr()
    assert vfm.main(["train", "-m", "sam", "-c", str(SMOKE), "--updates", "3", "--set", "command_budget=12",
                     "--set", "train_seeds=2", "-o", str(run)]) == 2  # (the stage's very config)
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "resume checkpoint was dropped" in err
    assert (run / "train.jsonl").read_bytes() == log


def test_the_run_layout_names_every_file_reproduce_writes(smoke_run):
    """Artifacts, TrainingRun and EvalRun own every path: each file the smoke run wrote into its artifacts
    and work folders (but the folder locks and TensorBoard's event files) is one they name."""
    files = vfm.PipelineFiles(smoke_run / "art", smoke_run / "work")
    named = {files.ledger, files.tables, files.tables_csv, files.figure, files.curves}

    def of_eval(run: vfm.EvalRun) -> set:
        return {run.config, run.records, run.source, run.summary}

    for m in vfm.METHODS:
        named |= {files.gif(m), *of_eval(files.evaluation(m, 9))}
        for model in files.shipped(m):
            work, saved = files.work_run(model), files.work_run(model).saved_model(3)
            named |= {model, *(files.training(model).root / name for name in vfm.TrainingRun.SHIPPED)}
            named |= {work.config, work.log, work.model, work.validation, work.selected, work.finished, saved}
            named |= of_eval(vfm.EvalRun(work.validation_run(saved)))
    written = {p for folder in ("art", "work") for p in (smoke_run / folder).rglob("*")
               if p.is_file() and p.name != ".lock" and p.parent.name != "tb"}
    assert len(written) > 100 and written - named == set()
    assert {files.training(model).root for m in vfm.LEARNED_METHODS for model in files.shipped(m)} == set(
        (smoke_run / "art" / "training").iterdir())


def test_a_stage_plays_the_config_it_carries_not_the_profile_as_it_is_now(tmp_path):
    """reproduce resolves each method's config once; its stages carry it (a child process or a Ray worker
    reads no profile), so a profile edited after the stages were made changes nothing they do."""
    profile = tmp_path / "profile.toml"
    shutil.copyfile(SMOKE, profile)
    cfgs = vfm.method_configs(profile, {"command_budget": 6}, ("rand",))
    (stage,) = vfm.eval_stages(cfgs, vfm.Artifacts(tmp_path / "art"), seed=4, episodes=1, workers=1)
    profile.write_text("obstacles_max = 2\nobstacles_min = 2\n")  # another world, were it read again
    vfm.run_stage(stage.kind, stage.args)
    run = vfm.EvalRun(tmp_path / "art" / "rand-seed4")
    assert run.config.read_text() == vfm.config_to_toml(cfgs["rand"])
    assert vfm.parse_records(run.records)[0]["commands"] <= 6


def test_the_ledger_says_which_machine_finished_which_stage(tmp_path, monkeypatch):
    """A run resumed on another CPU lists each stage under the machine that finished it; a stage
    redone there (the tables) moves to it, and a machine left with no stage leaves the list."""
    stages = [vfm.Stage("train a-t1000", "train", {}), vfm.Stage("eval a", "eval", {}, ("train a-t1000",)),
              vfm.Stage("tables", "tables", {}, ("eval a",))]
    first = vfm.Reproduction(vfm.PipelineFiles(tmp_path), Path("p.toml"), stages, cores=2)
    first.record("train a-t1000", 1.0)
    first.record("tables", 1.0)
    other = {"cpu_name": "another", "bf16_native": False, "cpu_capability": "AVX2"}
    monkeypatch.setattr(vfm, "cpu_facts", lambda: other)
    second = vfm.Reproduction(vfm.PipelineFiles(tmp_path), Path("p.toml"), stages, cores=2)
    second.record("eval a", 1.0, done=False)  # interrupted: nobody has finished it
    second.record("eval a", 1.0)
    second.record("tables", 1.0)
    machines = json.loads((tmp_path / "report.json").read_text())["machines"]
    assert [m["stages"] for m in machines] == [["train a-t1000"], ["eval a", "tables"]]
    assert machines[0]["machine"] == first.machine != machines[1]["machine"]
    assert machines[1]["machine"]["cpu_name"] == "another" and machines[1]["machine"]["cpu_capability"] == "AVX2"
    vfm.Reproduction(vfm.PipelineFiles(tmp_path), Path("p.toml"), stages, cores=2).record("train a-t1000", 1.0)
    machines = json.loads((tmp_path / "report.json").read_text())["machines"]
    assert [m["stages"] for m in machines] == [["train a-t1000", "eval a", "tables"]]  # the ledger's order


def test_the_ledger_lists_a_machines_stages_in_its_own_order_whatever_order_they_finished_in(tmp_path):
    """Stages side by side (or a run resumed after kill -9) finish in any order: report.json is the same."""
    stages = [vfm.Stage(f"eval {m}", "eval", {}) for m in ("a", "b", "c")] + [vfm.Stage("tables", "tables", {})]
    reports = []
    for order in (["eval c", "tables", "eval a", "eval b"], ["eval a", "eval b", "eval c", "tables"]):
        folder = tmp_path / str(len(reports))
        ledger = vfm.Reproduction(vfm.PipelineFiles(folder), Path("p.toml"), stages, cores=2)
        for name in order:
            ledger.record(name, 1.0)
        reports.append(json.loads((folder / "report.json").read_text()))
    assert reports[0]["machines"] == reports[1]["machines"]
    assert reports[0]["machines"][0]["stages"] == ["eval a", "eval b", "eval c", "tables"]


def test_stages_side_by_side_write_what_one_at_a_time_writes(smoke_run, tmp_path, capsys):
    """Two cores: trainings (1 thread each) and evaluations (1 worker) run two at a time, each in a
    child process with its own log and one progress line at a time: the same files as one at a time
    (SAM's two trainings and RAND: every kind of stage, side by side)."""
    assert run_in(tmp_path, SMOKE_ARGS + ["--cores", "2", "--methods", "sam,rand"]) == 0
    same_files_but_clocks(smoke_run / "art", tmp_path / "art")
    assert sorted(p.name for p in (tmp_path / "art" / "models").glob("*.pt")) == ["sam-t1000.pt", "sam-t1001.pt"]
    err = capsys.readouterr().err
    assert err.count("[started] ") == err.count("[finished] ") == 2 + 2 + 1 + 2 + 1
    assert "[train sam-t1000] train sam:" in err  # each output line names its stage
    assert "eval sam" in (tmp_path / "work" / "logs" / "eval-sam.log").read_text()
    report = json.loads((tmp_path / "art" / "report.json").read_text())
    assert report["machine"]["cores_used"] == 2
    stage_s = sum(s["seconds"] for s in report["stages"].values())
    assert report["wall_seconds"]["train"] < sum(report["stages"][f"train sam-t{k}"]["seconds"] for k in (1000, 1001))
    assert report["wall_seconds"]["total"] < stage_s  # stages overlapped


def test_a_failed_stage_side_by_side_is_one_line_and_a_rerun_resumes(tmp_path, capsys):
    art = tmp_path / "art"
    (art / "models").mkdir(parents=True)
    (art / "rand-seed9").mkdir()
    (art / "rand-seed9" / "episodes.jsonl").write_text("not a record\n")  # the rand evaluation will refuse it
    args = SMOKE_ARGS + ["--cores", "2", "--set", "train_seeds=1", "--methods", "sam,rand"]  # a training, two evals
    assert run_in(tmp_path, args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("vfm.py: error: stage 'eval rand' failed (vfm.py: error: ")
    report = json.loads((art / "report.json").read_text())
    assert report["stages"]["eval rand"]["done"] is False
    (art / "rand-seed9" / "episodes.jsonl").unlink()
    assert run_in(tmp_path, args) == 0
    report = json.loads((art / "report.json").read_text())
    assert all(s["done"] for s in report["stages"].values())


def test_a_ray_cluster_that_cannot_be_reached_is_one_line_before_anything_is_written(tmp_path, capfd, monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)  # (runs before the tests below start their instance)
    assert run_in(tmp_path, SMOKE_ARGS + ["--ray", "auto"]) == 2
    err = capfd.readouterr().err.strip()  # capfd: Ray's own C++ logs would go to file descriptor 2
    assert err.startswith("vfm.py: error: --ray auto: cannot connect (") and len(err.splitlines()) == 1
    assert not (tmp_path / "art").exists()
    assert run_in(tmp_path, SMOKE_ARGS + ["--train-gpus", "1"]) == 2  # GPUs per stage are Ray's to give
    assert "--train-gpus needs --ray" in capfd.readouterr().err


@pytest.fixture(scope="module")
def ray_instance():
    """A local Ray instance of 2 CPUs, started by the test as a user would start their own."""
    import ray  # pinned in requirements.txt: installed by make test, so never skipped

    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    yield ray
    ray.shutdown()


def test_reproduce_on_ray_writes_what_the_local_run_writes(smoke_run, ray_instance, tmp_path):
    """Each stage as a Ray task (SAM's two trainings and RAND's evaluation at once where the CPUs
    allow): the same episodes, models, selections, GIFs and ledger order as the local run, byte for byte."""
    assert run_in(tmp_path, SMOKE_ARGS + ["--ray", "auto", "--methods", "sam,rand"]) == 0
    same_files_but_clocks(smoke_run / "art", tmp_path / "art")
    assert (tmp_path / "art" / "models" / "sam-t1001.pt").is_file() and (tmp_path / "art" / "rand-seed9").is_dir()
    theirs = json.loads((tmp_path / "art" / "report.json").read_text())
    assert theirs["ray"]["nodes"] == 1 and theirs["ray"]["cpus"] == 2 and theirs["ray"]["wall_seconds"] > 0


def test_your_penalty_reaches_a_ray_task_and_its_error_comes_back_as_the_stages_line(ray_instance, tmp_path):
    (tmp_path / "pen.py").write_text("def boom(f, room_px, new_px):\n    raise RuntimeError('broke on ray')\n")
    cfg = vfm.load_config(SMOKE, "rand", {"penalty": f"{tmp_path / 'pen.py'}:boom", "command_budget": 6})
    stage = vfm.Stage("eval rand", "eval", vfm._play_args(cfg, [], seed=1, episodes=1, run_dir=str(tmp_path / "e")))
    tasks = vfm.RayTasks(ray_instance, {})
    tasks.start(stage)
    [(_, seconds, failure)] = tasks.finished()
    assert seconds is None and failure.startswith(f" on Ray: penalty {cfg.penalty}: RuntimeError: broke on ray ("), failure


def test_a_stage_no_ray_node_can_hold_is_refused_before_anything_is_written(ray_instance, tmp_path, capsys):
    assert run_in(tmp_path, SMOKE_ARGS + ["--ray", "auto", "--train-threads", "4"]) == 2
    err = [line for line in capsys.readouterr().err.strip().splitlines()  # (Ray may still be forwarding what an
           if "(ray_stage_task pid=" not in line]  # earlier test's tasks printed, in lines of its own)
    assert len(err) == 1 and "asks for 4 CPUs" in err[0] and "has 2 CPUs" in err[0]
    assert not (tmp_path / "art").exists()


def test_an_interrupted_stage_resumes(tmp_path, monkeypatch):
    out, work = tmp_path / "art", tmp_path / "work"
    args = ["reproduce", "--config", str(SMOKE), "--out", str(out), "--work", str(work), "--episodes", "3",
            "--workers", "1", "--updates", "2", "--budget", "10", "--methods", "sam,rand"] + ONE_AT_A_TIME
    real = vfm.run_episode
    calls = {"n": 0}

    def flaky(env, policy, seed, episode):
        calls["n"] += 1
        if env.cfg.method == "rand" and episode == 1 and calls["n"] < 100:
            calls["n"] = 100
            raise KeyboardInterrupt
        return real(env, policy, seed, episode)

    monkeypatch.setattr(vfm, "run_episode", flaky)
    assert vfm.main(args) == 130
    report = json.loads((out / "report.json").read_text())
    assert report["stages"]["eval rand"]["done"] is False
    assert len((out / "rand-seed9" / "episodes.jsonl").read_text().splitlines()) == 1  # kept, not lost
    # A fresh machine has the artifacts but not WORK (the checkpoints): the finished training stages
    # left all they need in OUT, so the run still finishes.
    shutil.rmtree(work)
    assert vfm.main(args) == 0
    assert (out / "training-curves.png").stat().st_size > 100
    assert len((out / "rand-seed9" / "episodes.jsonl").read_text().splitlines()) == 3


def test_dockerfile_installs_what_the_makefile_installs_and_runs_the_kit():
    docker = (ROOT / "Dockerfile").read_text()
    make = (ROOT / "Makefile").read_text()
    assert re.search(r"^FROM python:3\.11-slim@sha256:[0-9a-f]{64}$", docker, re.M)  # pinned by digest
    assert re.search(r"pip install .*-r requirements\.txt", docker)
    assert re.search(r"pip install .*-r requirements\.txt", make)
    assert "COPY requirements.txt" in docker and "COPY vfm.py" in docker and "COPY configs configs" in docker
    assert 'ENTRYPOINT ["python", "vfm.py"]' in docker
    reqs = [l for l in (ROOT / "requirements.txt").read_text().splitlines() if l.strip() and not l.startswith("#")]
    assert all("==" in l for l in reqs) and "torch==2.13.0" in reqs


def test_the_final_gate_runs_before_any_seed9_evaluation_of_its_method():
    files = vfm.PipelineFiles(Path("art"), Path("work"))
    stages = vfm.reproduce_stages(vfm.method_configs(SMOKE, {"gate_episodes": 3, "train_seeds": 2}), files, 9, 2, 1, 0.0)
    names = [s.name for s in stages]
    for m in vfm.LEARNED_METHODS:
        gate = stages[names.index(f"gate {m}")]
        assert gate.args.seed == 1 and gate.args.episodes == 3 and gate.args.run_dir == f"art/gate/{m}-seed1"
        assert set(gate.needs) == {f"train {m}-t1000", f"train {m}-t1001"}
        assert f"gate {m}" in stages[names.index(f"eval {m}")].needs
        assert stages[names.index(f"gif {m}")].needs == (f"eval {m}",)  # a GIF plays room 0 of seed 9: after the gate too
    assert not any(n.startswith("gate") for n in (s.name for s in vfm.reproduce_stages(
        vfm.method_configs(SMOKE, {}), files, 9, 2, 1, 0.0)))  # smoke.toml: gate_episodes = 0


def test_a_stage_takes_its_kinds_arguments_and_a_stray_one_is_one_line(capsys):
    """Stages carry typed arguments (a typo fails where the stage is made, not in a child process); what
    a child process receives as JSON is checked against its kind's fields."""
    files = vfm.PipelineFiles(Path("art"), Path("work"))
    stages = vfm.reproduce_stages(vfm.method_configs(SMOKE, {"gate_episodes": 3}), files, 9, 2, 1, 0.0)
    assert {type(s.args).__name__ for s in stages} == {"TrainArgs", "PlayArgs", "GatherArgs"}
    assert all(isinstance(s.args, vfm.STAGE_KINDS[s.kind].args) for s in stages)
    capsys.readouterr()
    assert vfm.main(["stage", "eval", json.dumps({"method": "rand", "seeds": 9})]) == 2
    said = capsys.readouterr().err.strip().splitlines()
    assert len(said) == 1 and said[0].startswith("vfm.py: error: stage eval: ") and "'seeds'" in said[0]


def test_the_gate_plays_the_rooms_after_the_validations_and_eval_first_room_replays_them(smoke_run, tmp_path):
    """Selection chooses on rooms 0..select_episodes-1 of select_seed; the gate then plays gate_episodes rooms
    that selection never saw, from room select_episodes on: the same records as `eval --first-room`."""
    work = smoke_run / "work" / "sam-t1000"
    chosen = {json.loads(l)["episode"] for f in (work / "validation").glob("u*/episodes.jsonl")
              for l in f.read_text().splitlines()}
    assert chosen == {0}  # smoke.toml: select_episodes = 1
    models = [smoke_run / "art" / "models" / f"sam-t{k}.pt" for k in (1000, 1001)]
    cfgs = vfm.method_configs(SMOKE, {"command_budget": 12, "gate_episodes": 2}, ("sam",))
    files = vfm.PipelineFiles(tmp_path / "art", tmp_path / "work")
    (gate,) = vfm.gate_stages(cfgs, files, 1, {"sam": models})
    vfm.run_stage(gate.kind, gate.args)
    played = vfm.parse_records(files.gate("sam", 1).records)
    assert [(r["train_seed"], r["episode"]) for r in played] == [(k, e) for k in (1000, 1001) for e in (1, 2)]
    argv = ["eval", "-m", "sam", "-c", str(SMOKE), "--budget", "12", "-s", "1", "--first-room", "1", "-n", "2",
            "-o", str(tmp_path / "replay")] + [a for m in models for a in ("--checkpoint", str(m))]
    assert vfm.main(argv) == 0
    assert (tmp_path / "replay" / "episodes.jsonl").read_bytes() == files.gate("sam", 1).records.read_bytes()
    assert vfm.main(argv) == 0  # a rerun resumes after the last room it holds: nothing more to play
    assert vfm.main(argv[:argv.index("--first-room")] + argv[argv.index("--first-room") + 2:]) == 2  # rooms 0, 1: refused
    assert (tmp_path / "replay" / "summary.json").read_bytes() == files.gate("sam", 1).summary.read_bytes()
    apart = vfm.PipelineFiles(tmp_path / "apart", tmp_path / "work")
    for model in models[::-1]:  # a model at a time (a point over sessions), the later seed first: the same files
        (gate,) = vfm.gate_stages(cfgs, apart, 1, {"sam": [model]})
        vfm.run_stage(gate.kind, gate.args)
    for name in ("episodes.jsonl", "source.json", "gate.json", "config.toml", "summary.json"):
        assert (apart.gate("sam", 1).root / name).read_bytes() == (files.gate("sam", 1).root / name).read_bytes(), name
    more = dataclasses.replace(gate.args, episodes=3)  # a model merged on 2 rooms is not played on 3 over them
    with pytest.raises(vfm.KitError, match="holds 2 episodes of training seed 1000, not 3"):
        vfm.run_stage(gate.kind, more)
    other = dataclasses.replace(gate.args, config=vfm.config_to_toml(dataclasses.replace(cfgs["sam"], gamma=0.5)))
    with pytest.raises(vfm.KitError, match="holds a run with a different config"):  # refused before any room
        vfm.run_stage(gate.kind, other)


def test_a_stuck_run_or_a_plateau_at_the_gate_stops_the_run_and_failures_alone_are_reported(smoke_run, tmp_path,
                                                                                               monkeypatch, capsys):
    """The gate is an alarm: a stuck run of 10 or a plateau (the kit's failure modes) stops the run in one
    line naming the model and what it needs; a model that failed rooms while it kept moving is the
    method's result, said in one line and kept in gate.json. gate.json keeps every model's numbers."""
    models = [str(smoke_run / "art" / "models" / f"sam-t{k}.pt") for k in (1000, 1001)]
    gate_cfg = vfm.load_config(SMOKE, "sam", {"command_budget": 12, "gate_episodes": 2})
    args = dict(config=vfm.config_to_toml(gate_cfg), method="sam", seed=1, episodes=2, workers=1, checkpoints=models,
                run_dir=str(tmp_path / "gate" / "sam-seed1"))
    cfg = vfm.load_config(SMOKE, "sam", {"command_budget": 12})
    records = [{"train_seed": k, "failed": False, "stuck_streak": 3} for k in (1000, 1001)]
    clean = vfm.gate_verdicts(cfg, [Path(m) for m in models], records)
    assert [v["passed"] for v in clean] == [v["loop_free"] for v in clean] == [
        v["plateau"] <= vfm.GATE_PLATEAU_MAX for v in clean]
    lost = vfm.gate_verdicts(cfg, [Path(m) for m in models], [{**r, "failed": True} for r in records])
    assert [(v["failures"], v["loop_free"], v["passed"]) for v in lost] == [(1, c["loop_free"], False) for c in clean]
    stuck = vfm.gate_verdicts(cfg, [Path(m) for m in models], [{**r, "stuck_streak": 10} for r in records])
    assert not any(v["loop_free"] or v["passed"] for v in stuck)
    failed = [{**v, "failures": 1, "loop_free": True, "passed": False} for v in clean]  # moving, yet failed

    monkeypatch.setattr(vfm, "gate_verdicts", lambda *a: failed)
    capsys.readouterr()
    vfm.run_stage("gate", args)  # failures alone: no stop
    said = capsys.readouterr().err.strip().splitlines()
    assert [l for l in said if l.startswith("gate:")] == [
        f"gate: sam-t{k}.pt failed 1 of 1 rooms of seed 1 with no stuck run of 10 (longest 3) and no plateau: the "
        f"method's result, reported, not a stop ({tmp_path / 'gate' / 'sam-seed1' / 'gate.json'})" for k in (1000, 1001)]
    monkeypatch.setattr(vfm, "gate_verdicts", lambda *a: stuck)
    with pytest.raises(vfm.KitError, match=r"gate: sam-t1000\.pt failed on 1 rooms of seed 1 .*needs 0, < 10, <= 0\.01"):
        vfm.run_stage("gate", args)
    verdicts = json.loads((tmp_path / "gate" / "sam-seed1" / "gate.json").read_text())
    assert [v["train_seed"] for v in verdicts] == [1000, 1001] and [v["stuck"]["longest"] for v in verdicts] == [10, 10]
    assert all(set(v) >= {"failures", "stuck", "plateau", "loop_free", "passed", "barren"} for v in verdicts)
    assert len((tmp_path / "gate" / "sam-seed1" / "episodes.jsonl").read_text().splitlines()) == 4  # 2 rooms x 2 models


def test_a_barren_run_at_the_gate_is_an_alarm_line_and_gate_json_keeps_it(smoke_run, tmp_path, monkeypatch, capsys):
    """A loop that keeps moving (a barren run of BARREN_RUN_COMMANDS) is the method's behaviour: the gate
    says it in one line per model and keeps it in gate.json, and the run goes on."""
    models = [Path(smoke_run / "art" / "models" / f"sam-t{k}.pt") for k in (1000, 1001)]
    cfg = vfm.load_config(SMOKE, "sam", {"command_budget": 12})
    long = vfm.BARREN_RUN_COMMANDS
    records = [{"train_seed": k, "failed": False, "stuck_streak": 0, "barren_streak": b} for k, b in
               ((1000, long), (1000, 3), (1001, long - 1))]
    verdicts = vfm.gate_verdicts(cfg, models, records)
    assert [(v["barren"], v["barren_alarm"]) for v in verdicts] == [
        ({"longest": long, "runs": 1, "n": 2}, True), ({"longest": long - 1, "runs": 0, "n": 1}, False)]
    assert vfm.barren_alarm(verdicts[0], 1) == (
        f"gate alarm: sam-t1000.pt had a barren run of {long} or more commands (each marking < {vfm.BARREN_NEW_PX} "
        f"new px) in 1 of 2 rooms of seed 1 (longest {long}): a loop that moves, reported, not a stop")
    moving = [{**v, "loop_free": True, "passed": True} for v in verdicts]
    monkeypatch.setattr(vfm, "gate_verdicts", lambda *a: moving)
    args = dict(config=vfm.config_to_toml(cfg), method="sam", seed=1, episodes=1, workers=1,
                checkpoints=[str(m) for m in models], run_dir=str(tmp_path / "gate" / "sam-seed1"))
    capsys.readouterr()
    vfm.run_stage("gate", args)  # no stop
    said = capsys.readouterr().err.strip().splitlines()
    assert [l for l in said if l.startswith("gate alarm:")] == [vfm.barren_alarm(moving[0], 1)]
    assert json.loads((tmp_path / "gate" / "sam-seed1" / "gate.json").read_text()) == moving


class TwoAtOnce(vfm.Executor):
    """An executor whose two stages end in the same poll, the first of them failed."""

    def __init__(self):
        self.started = []

    def start(self, s):
        self.started.append(s)

    def finished(self):
        ended = [(s, 1.0, " (boom)" if s.name == "eval a" else None) for s in self.started]
        self.started = []
        return ended

    def stop(self, exc):
        return []


def test_a_stage_that_ends_beside_a_failed_one_is_recorded_done(tmp_path):
    """The scheduler records every stage that ended before it stops the run on the failed one."""
    stages = [vfm.Stage("eval a", "eval", {}), vfm.Stage("eval b", "eval", {})]
    ledger = vfm.Reproduction(vfm.PipelineFiles(tmp_path), Path("p.toml"), stages, cores=2)
    with pytest.raises(vfm.KitError, match=r"stage 'eval a' failed \(boom\); rerun to resume"):
        vfm.run_stages(stages, ledger, TwoAtOnce())
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["stages"]["eval a"]["done"] is False and report["stages"]["eval b"]["done"] is True


def test_a_point_run_a_model_a_session_merges_into_what_one_run_of_it_writes(smoke_run, tmp_path, capsys):
    """`--train-seed` a session at a time, nothing carried over but OUT (the work folder and the models go): SAM's
    trainings, gate, seed-9 evaluation and ledger end as the whole run's, byte for byte but clocks; meanwhile the
    ledger says how far the point is, and a seed the point does not train is one line."""
    args, art = SMOKE_ARGS + ONE_AT_A_TIME + ["--methods", "sam"], tmp_path / "art"
    assert run_in(tmp_path, args + ["--train-seed", "1000"]) == 0
    report = json.loads((art / "report.json").read_text())
    assert report["stages"]["eval sam"] == {"done": False, "seconds": report["stages"]["eval sam"]["seconds"],
                                            "seeds": [1000]}
    assert "train sam-t1001" not in report["stages"] and report["stages"]["gif sam"]["done"]
    assert {r["train_seed"] for r in vfm.parse_records(art / "sam-seed9" / "episodes.jsonl")} == {1000}
    point = vfm.load_point("S", art, 9)  # the scale study tables a point still running as partial
    md = vfm.scale_markdown([point], {"S": 1e-4}, {"S": 1e9}, {"S": vfm.scale_comparisons(point)}, "note")
    assert set(point.records) == {"sam"} and "| 1 of 2 | 2 |" in md
    shutil.rmtree(tmp_path / "work")
    (art / "models" / "sam-t1000.pt").unlink()
    assert run_in(tmp_path, args + ["--train-seed", "1001"]) == 0
    same_files_but_clocks(smoke_run / "art", art)
    assert not list(art.rglob(vfm.PARTS_DIR))
    whole, ours = ({n: {k: v for k, v in e.items() if k != "seconds"} for n, e in json.loads(
        (d / "report.json").read_text())["stages"].items()} for d in (smoke_run / "art", art))
    assert all(ours[n] == whole[n] for n in ours if n not in ("tables", "curves"))  # (they gather every method there)
    assert ours["eval sam"]["seeds"] == [1000, 1001]
    assert ours["curves"]["needs"] == ["train sam-t1001"]  # (what made it redo: this run's training)
    capsys.readouterr()
    assert run_in(tmp_path, args + ["--train-seed", "1002"]) == 2
    assert capsys.readouterr().err.strip() == ("vfm.py: error: --train-seed 1002: not a training seed of sam "
                                               "(1000, 1001)")
