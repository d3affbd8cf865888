"""The CLI end to end on a tiny profile: eval, resume, determinism, render, bench, bad input."""
import json
import subprocess
import sys
from pathlib import Path

import imageio.v3 as iio
import pytest

import vfm

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.toml"


def run(*args: str) -> subprocess.CompletedProcess:
    """`python vfm.py ARGS` as its own process (where the process itself is what a test checks)."""
    return subprocess.run([sys.executable, str(ROOT / "vfm.py"), *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)


def run_here(capfd, *args: str) -> tuple[int, str, str]:
    """vfm.main(ARGS) in this process, as `python vfm.py` calls it: exit code, stdout, stderr."""
    capfd.readouterr()
    code = vfm.main(list(args))
    out, err = capfd.readouterr()
    return code, out, err


@pytest.fixture
def tiny(tmp_path) -> Path:
    path = tmp_path / "tiny.toml"
    path.write_text("command_budget = 25\nobstacles_max = 8\n")
    return path


def test_eval_writes_records_and_resumes(tmp_path, tiny, capsys):
    out = tmp_path / "run"
    assert vfm.main(["eval", "-m", "rand", "-n", "2", "-s", "9", "-o", str(out), "-c", str(tiny)]) == 0
    lines = (out / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 2
    rec = json.loads(lines[0])
    # every field but "shift", which only a shifted world's records carry (tests/test_shifts.py)
    assert set(rec) == set(vfm.RECORD_FIELDS) - {"shift"} and rec["method"] == "rand" and rec["seed"] == 9
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == 2 and "grer" in summary and "mean" in summary["grer"]
    assert "command_budget = 25" in (out / "config.toml").read_text()
    # Resume: only the missing episodes run, and the result equals a straight run.
    assert vfm.main(["eval", "-m", "rand", "-n", "4", "-s", "9", "-o", str(out), "-c", str(tiny)]) == 0
    straight = tmp_path / "straight"
    assert vfm.main(["eval", "-m", "rand", "-n", "4", "-s", "9", "-o", str(straight), "-c", str(tiny)]) == 0
    resumed = (out / "episodes.jsonl").read_bytes()
    assert resumed.splitlines()[:2] == [l.encode() for l in lines]
    assert resumed == (straight / "episodes.jsonl").read_bytes()


def test_torn_last_line_is_repaired_on_resume(tmp_path, tiny):
    out = tmp_path / "run"
    assert vfm.main(["eval", "-m", "rand", "-n", "2", "-o", str(out), "-c", str(tiny)]) == 0
    good = (out / "episodes.jsonl").read_bytes()
    with open(out / "episodes.jsonl", "ab") as fh:
        fh.write(b'{"method": "rand", "seed": 9, "epis')  # a crash mid-write
    assert vfm.main(["eval", "-m", "rand", "-n", "3", "-o", str(out), "-c", str(tiny)]) == 0
    text = (out / "episodes.jsonl").read_bytes()
    assert text.startswith(good) and len(text.splitlines()) == 3


def test_eval_is_byte_identical_across_processes(tmp_path, tiny):
    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        p = run("eval", "--method", "rand", "--episodes", "2", "--seed", "5", "--out", str(d), "--config", str(tiny))
        assert p.returncode == 0, p.stderr
    assert (a / "episodes.jsonl").read_bytes() == (b / "episodes.jsonl").read_bytes()


def test_bad_inputs_give_one_line_and_exit_2(tmp_path, tiny, capfd):
    bad_cfg = tmp_path / "bad.toml"
    bad_cfg.write_text("sensor_range_m = -1\n")
    typo_cfg = tmp_path / "typo.toml"
    typo_cfg.write_text("sensor_rnage_m = 0.3\n")
    broken = tmp_path / "broken.toml"
    broken.write_text("= = =\n")
    cases = [
        (["eval", "--method", "nope", "--out", str(tmp_path / "x")], "unknown method"),
        (["eval", "--method", "rand", "--out", str(tmp_path / "x"), "--config", str(bad_cfg)], "sensor_range_m"),
        (["eval", "--method", "rand", "--out", str(tmp_path / "x"), "--config", str(typo_cfg)], "sensor_rnage_m"),
        (["eval", "--method", "rand", "--out", str(tmp_path / "x"), "--config", str(broken)], "not valid TOML"),
        (["eval", "--method", "rand", "--out", str(tmp_path / "x"), "--config", str(tmp_path / "none.toml")], "not found"),
        (["eval", "--method", "rand", "--out", str(tmp_path / "x"), "--episodes", "0"], "--episodes"),
        (["eval", "--method", "rand", "--out", str(tmp_path / "x"), "--frobnicate"], "--frobnicate"),
        (["render", "--method", "rand", "--out", str(tmp_path / "x.png")], ".gif"),
    ]
    p = run(*cases[1][0])  # one as its own process: exit status and stderr as a shell sees them
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and cases[1][1] in p.stderr, p.stderr
    for args, needle in cases:  # the rest through vfm.main, as `python vfm.py` calls it
        code, _, stderr = run_here(capfd, *args)
        assert code == 2, args
        lines = [l for l in stderr.splitlines() if l.strip()]
        assert len(lines) == 1 and needle in lines[0] and "Traceback" not in stderr, (args, stderr)


def test_resume_refuses_another_method_or_config(tmp_path, tiny, capsys):
    out = tmp_path / "run"
    assert vfm.main(["eval", "-m", "rand", "-n", "1", "-o", str(out), "-c", str(tiny)]) == 0
    before = (out / "episodes.jsonl").read_bytes()
    assert vfm.main(["eval", "-m", "rand", "-n", "2", "-o", str(out)]) == 2  # other config
    assert vfm.main(["eval", "-m", "rand", "-n", "2", "-s", "3", "-o", str(out), "-c", str(tiny)]) == 2  # other seed
    assert "different config" in capsys.readouterr().err
    assert (out / "episodes.jsonl").read_bytes() == before  # nothing written is damaged


def test_malformed_records_file_is_named(tmp_path, tiny, capsys):
    out = tmp_path / "run"
    assert vfm.main(["eval", "-m", "rand", "-n", "1", "-o", str(out), "-c", str(tiny)]) == 0
    path = out / "episodes.jsonl"
    path.write_text(path.read_text() + "not json\n")
    assert vfm.main(["eval", "-m", "rand", "-n", "3", "-o", str(out), "-c", str(tiny)]) == 2
    assert f"{path}:2" in capsys.readouterr().err


def test_render_writes_a_gif(tmp_path, tiny):
    gif = tmp_path / "ep.gif"
    p = run("render", "--method", "rand", "--seed", "9", "--episode", "1", "--out", str(gif),
            "--config", str(tiny), "--max-frames", "20")
    assert p.returncode == 0, p.stderr
    frames = iio.imread(gif, index=None)
    assert frames.ndim == 4 and 10 <= len(frames) <= 20 + 9 and frames.shape[-1] in (3, 4)
    assert frames[0].std() > 10  # a real picture, not a blank canvas
    assert not (frames[0] == frames[len(frames) // 2]).all()  # and it moves


def train_model_bytes(out: Path, threads: int, cores: set[int] | None) -> bytes:
    """A short smoke training with `threads` torch threads, on the given cores only (None: all)."""
    pin = (lambda: __import__("os").sched_setaffinity(0, cores)) if cores else None
    p = subprocess.run([sys.executable, str(ROOT / "vfm.py"), "train", "-m", "sam-vfm-sig", "-c", str(SMOKE),
                        "--updates", "12", "--set", f"train_threads={threads}", "-o", str(out)],
                       capture_output=True, text=True, cwd=ROOT, timeout=300, preexec_fn=pin)
    assert p.returncode == 0, p.stderr
    assert f"train_threads = {threads}" in (out / "config.toml").read_text()  # part of the resolved config
    return (out / "model.pt").read_bytes()


@pytest.mark.parametrize("threads", [1, 2])
def test_a_training_writes_the_same_model_bytes_on_one_core_and_on_all(tmp_path, threads):
    """The thread count is the config's, not the machine's: pinned to one core (taskset -c 0) or
    free on every core, the same model (the old code followed the core count: different bytes)."""
    assert train_model_bytes(tmp_path / "one", threads, {0}) == train_model_bytes(tmp_path / "all", threads, None)


def test_bench_json_has_the_fields():
    p = run("bench", "--json", "--steps", "20", "--timed-updates", "0")
    assert p.returncode == 0, p.stderr
    data = json.loads(p.stdout)
    for key in ("env_sam_step_ms", "env_stcom_step_ms", "env_reset_ms", "scans_per_step"):
        assert data[key] > 0
    # the paper's 128 px fp32 inputs take more room than the cpu profile's 64 px bf16 ones
    assert 0 < data["replay_bytes_per_transition_cpu"] < data["replay_bytes_per_transition"] / 4
    assert "train_step_s" not in data  # --timed-updates 0 skips every network timing
    assert data["train_threads"] == 1 and data["eval_threads"] == 1  # what the trainings and evaluations use
    assert data["train_slots"] == max(data["cores"] // data["train_threads"], 1)
    assert data["bf16_native"] == vfm.cpu_bf16_native()  # without it, bench skips the paper's bf16 update


@pytest.mark.parametrize("caps, native", [
    ({"architecture": "x86_64", "avx2": True, "avx512_bw": False}, False),  # an AVX2 EPYC: reference convolutions
    ({"architecture": "x86_64", "avx512_bw": True, "avx512_vl": True, "avx512_dq": True}, True),
    ({"architecture": "x86_64", "avx512_bw": True, "avx512_vl": False, "avx512_dq": True}, False),
    ({"architecture": "x86_64", "avx_ne_convert": True}, True),
    ({"architecture": "aarch64"}, True),  # not measured: no warning
])
def test_bf16_native_follows_the_cpu_capabilities(caps, native):
    assert vfm.cpu_bf16_native(caps) is native


def test_bf16_on_a_cpu_without_it_is_warned_once_fp32_never():
    bf16 = vfm.load_config(SMOKE, "sam", {"precision": "bf16", "device": "cpu"})
    fp32 = vfm.load_config(SMOKE, "sam", {"precision": "fp32", "device": "cpu"})
    warning = vfm.slow_bf16_warning([fp32, bf16], native=False)
    assert warning is not None and len(warning.splitlines()) == 1 and "--set precision=fp32" in warning
    assert vfm.slow_bf16_warning([bf16], native=True) is None
    assert vfm.slow_bf16_warning([fp32], native=False) is None


def test_bench_train_step_times_whole_training_steps(monkeypatch):
    updates, env_steps = [], []
    update, step = vfm.Learner.update, vfm.VfmEnv.step
    monkeypatch.setattr(vfm.Learner, "update", lambda self, *a: updates.append(1) or update(self, *a))
    monkeypatch.setattr(vfm.VfmEnv, "step", lambda self, *a: env_steps.append(1) or step(self, *a))
    seconds = vfm.bench_train_step(vfm.load_config(SMOKE, "sam-vfm-sig"), 4)
    assert seconds > 0
    # each timed step is an env step plus an update: the warm-up and the 4 timed ones
    assert len(updates) == 4 + vfm.BENCH_WARMUP_UPDATES
    assert len(env_steps) >= len(updates)


def test_bench_holds_the_update_against_the_machine_s_gemm_and_times_the_paper_network_only_when_asked():
    cfg = vfm.load_config(SMOKE, "sam-vfm-sig")
    quick = vfm.bench_networks(cfg, None, 1, 1, 10.0)
    assert quick["update_gflops_cpu"] > 0 and quick["gemm_fp32_gflops"] > 0
    assert quick["update_share_of_gemm"] == pytest.approx(quick["update_gflops_cpu"] / quick["gemm_fp32_gflops"],
                                                          rel=0.01)
    assert (quick["gemm_bf16_gflops"] is None) is not vfm.cpu_bf16_native()  # bf16's rate only where it is native
    assert not any(k.startswith("update_s_paper") for k in quick)  # the default bench skips the paper network
    full = vfm.bench_networks(cfg, cfg, 1, 1, 10.0)
    assert full["update_s_paper_fp32"] > 0 and "update_s_paper_bf16" in full
    flops = vfm.update_flops(cfg)
    assert flops / quick["update_s_cpu"] / 1e9 == pytest.approx(quick["update_gflops_cpu"], rel=0.01)


def test_bench_times_trainings_side_by_side():
    medians = vfm.bench_train_side_by_side(vfm.load_config(SMOKE, "sam-vfm-sig"), 3, 2)
    assert len(medians) == 2 and all(m > 0 for m in medians)


def test_bench_update_measures_a_real_update():
    assert vfm.bench_update(vfm.load_config(SMOKE, "sam-vfm-sig"), 1) > 0


def test_help_on_every_command(capfd):
    p = run("--help")
    assert p.returncode == 0 and "Usage" in p.stdout
    for command in vfm.app.registered_commands:
        if not command.hidden:
            code, out, _ = run_here(capfd, command.name, "--help")
            assert code == 0 and "Usage" in out, command.name


def test_train_smoke_then_eval_and_render_its_checkpoint(tmp_path, capfd):
    """Train, eval (in this process and as its own with two workers: the same records) and render."""
    out = tmp_path / "train"
    assert vfm.main(["train", "--method", "sam-vfm-sig", "--config", str(SMOKE), "--out", str(out),
                     "--train-seed", "1001"]) == 0
    for name in ("model.pt", "checkpoint.pt", "config.toml", "train.jsonl", "validation.jsonl", "selected.json"):
        assert (out / name).is_file()
    assert "train_seed = 1001" in (out / "config.toml").read_text()
    assert any((out / "tb").glob("events.out.tfevents.*"))
    lines = [json.loads(l) for l in (out / "train.jsonl").read_text().splitlines()]
    episodes = [l for l in lines if l.get("kind") != "health"]
    health = [l for l in lines if l.get("kind") == "health"]
    assert episodes and {"step", "episode", "reward", "loss", "q_max", "epsilon", "steps_per_s"} <= set(episodes[-1])
    assert episodes[-1]["updates"] <= 200 and episodes[-1]["epsilon"] == pytest.approx(0.1)
    assert health and {"q_spread", "dead_head1", "dead_head2", "healthy"} <= set(health[-1])
    assert sorted(p.name for p in (out / "models").glob("u*.pt")) == ["u000100.pt", "u000200.pt"]
    assert "shipped the model at" in capfd.readouterr().err  # the choice is said, with its seed-1 scores
    ev = tmp_path / "eval"
    assert vfm.main(["eval", "--method", "sam-vfm-sig", "--config", str(SMOKE), "--checkpoint", str(out / "model.pt"),
                     "--episodes", "2", "--out", str(ev)]) == 0
    assert len((ev / "episodes.jsonl").read_text().splitlines()) == 2
    # the records name the model's own training run (from the model file; the config says 1000)
    assert json.loads((ev / "source.json").read_text())["models"] == [
        {"train_seed": 1001, "checkpoint": str(out / "model.pt"), "sha256": vfm.file_digest(out / "model.pt")}]
    assert {json.loads(l)["train_seed"] for l in (ev / "episodes.jsonl").read_text().splitlines()} == {1001}
    ev2 = tmp_path / "eval2"
    p = run("eval", "--method", "sam-vfm-sig", "--config", str(SMOKE), "--checkpoint", str(out / "model.pt"),
            "--episodes", "2", "--out", str(ev2), "--workers", "2")
    assert p.returncode == 0, p.stderr
    assert (ev / "episodes.jsonl").read_bytes() == (ev2 / "episodes.jsonl").read_bytes()
    gif = tmp_path / "q.gif"
    assert vfm.main(["render", "--method", "sam-vfm-sig", "--config", str(SMOKE), "--checkpoint", str(out / "model.pt"),
                     "--episode", "0", "--out", str(gif), "--max-frames", "12"]) == 0
    frames = iio.imread(gif, index=None)
    assert frames.shape[2] == 5 * vfm.CHANNEL_PX  # overhead, robot, VFM, distance and the Q-map
    # A checkpoint of another method is refused with one line.
    code, _, err = run_here(capfd, "eval", "--method", "st-com", "--config", str(SMOKE), "--checkpoint",
                            str(out / "model.pt"), "--episodes", "1", "--out", str(tmp_path / "x"))
    assert code == 2 and "holds a sam-vfm-sig network" in err and len(err.strip().splitlines()) == 1


def test_checkpoint_option_errors(tmp_path, capfd):
    code, _, err = run_here(capfd, "eval", "--method", "sam", "--episodes", "1", "--out", str(tmp_path / "a"))
    assert code == 2 and "needs --checkpoint" in err
    code, _, err = run_here(capfd, "eval", "--method", "rand", "--episodes", "1", "--out", str(tmp_path / "b"),
                            "--checkpoint", str(tmp_path / "m.pt"))
    assert code == 2 and "takes none" in err
    code, _, err = run_here(capfd, "train", "--method", "rand", "--config", str(SMOKE), "--out", str(tmp_path / "c"))
    assert code == 2 and "nothing to train" in err


def test_ctrl_c_saves_a_checkpoint_and_exits_cleanly(tmp_path):
    import signal
    import time
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, str(ROOT / "vfm.py"), "train", "--method", "sam", "--config",
                             str(SMOKE), "--out", str(out), "--updates", "100000"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    deadline = time.time() + 120
    while not (out / "train.jsonl").exists() and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(2.0)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "checkpoint saved" in stderr and "Traceback" not in stderr
    assert (out / "checkpoint.pt").is_file()


def test_curves_plots_training_logs_and_names_a_bad_line(tmp_path, capsys):
    run_dir = tmp_path / "r"
    run_dir.mkdir()
    rows = [{"step": 10 * i, "episode": i, "reward": float(-i), "length": 5 + i} for i in range(30)]
    (run_dir / "train.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    png = tmp_path / "c.png"
    assert vfm.main(["curves", "--runs", str(run_dir), "--out", str(png)]) == 0
    img = iio.imread(png)
    assert img.shape[0] > 200 and img.shape[1] > 400 and img.std() > 5
    (run_dir / "train.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows[:3]) + "{oops\n")
    assert vfm.main(["curves", "--runs", str(run_dir), "--out", str(png)]) == 2
    assert f"{run_dir / 'train.jsonl'}:4" in capsys.readouterr().err
    # a torn tail (killed mid-write): read past with one warning line, the whole lines plotted
    (run_dir / "train.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"step": 30')
    png.unlink()
    assert vfm.main(["curves", "--runs", str(run_dir), "--out", str(png)]) == 0
    said = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
    assert said == [f"warning: {run_dir / 'train.jsonl'}:31: a torn last line (the run stopped mid-write), left out"]
    assert png.is_file() and len(vfm.read_train_log(run_dir / "train.jsonl")) == 30


def test_frame_sink_spreads_frames_over_the_whole_episode():
    sink = vfm.FrameSink(10)
    for k in range(1000):
        sink.offer(lambda k=k: k, force=k == 999)
    assert 5 <= len(sink.frames) <= 11 and sink.frames[0] == 0 and sink.frames[-1] == 999
    assert sink.frames[len(sink.frames) // 2] > 300  # the middle of the episode is in, not only its start


def test_atomic_output_keeps_the_old_file_when_a_write_fails(tmp_path):
    target = tmp_path / "tables.md"
    vfm.atomic_write_text(target, "old\n")
    with pytest.raises(RuntimeError):
        with vfm.atomic_output(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("crash mid-write")
    assert target.read_text() == "old\n" and sorted(p.name for p in tmp_path.iterdir()) == ["tables.md"]
    vfm.atomic_write_text(target, "new\n")
    assert target.read_text() == "new\n"


# An option name that several commands take, and the words its help must hold there: one meaning per name.
OPTION_MEANINGS = {"--budget": "command_budget", "--checkpoint": "of a learned method", "--config": "profile",
                   "--device": "cpu, cuda or auto", "--episodes": "episodes", "--method": "one of:",
                   "--runs": "run directories", "--seed": "room seed", "--set": "override a config field",
                   "--updates": "total_updates", "--workers": "processes that play episodes",
                   "--label": "the records' name", "--allow-code": "run code that a config file",
                   "--key": "metric to compare", "--cores": "cores a local run keeps busy",
                   "--train-seed": "training seed"}
WRITES_TO = ("directory", "folder", "file")  # --out: where the command writes, whatever it writes


def test_every_option_name_means_one_thing_in_every_command_that_takes_it():
    import typer
    uses: dict[str, list] = {}
    for command, sub in typer.main.get_command(vfm.app).commands.items():
        for p in (p for p in sub.params if p.param_type_name == "option"):
            long = next(o for o in p.opts if o.startswith("--"))
            uses.setdefault(long, []).append((command, sorted(set(p.opts) - {long}), p.is_flag, p.type.name, p.help))
    for name, each in ((n, u) for n, u in uses.items() if len(u) > 1):
        commands = ", ".join(u[0] for u in each)
        assert len({(str(s), f, t) for _, s, f, t, _ in each}) == 1, f"{name} ({commands}): one kind of value"
        if name == "--out":
            assert all(any(w in h for w in WRITES_TO) for *_, h in each), commands
        else:
            assert name in OPTION_MEANINGS, f"{name} ({commands}) is shared: say its one meaning in OPTION_MEANINGS"
            assert all(OPTION_MEANINGS[name] in h for *_, h in each), f"{name}: {commands}"


def test_a_renamed_option_is_refused_in_one_line_naming_the_new_one(capsys):
    for argv, new in ((["bench", "--updates", "0"], "--timed-updates"), (["scale", "--paper=x.toml"], "--paper-profile"),
                      (["reproduce", "--train-cpus", "2"], "--train-threads")):
        assert vfm.main(argv) == 2
        said = capsys.readouterr().err.strip().splitlines()
        assert len(said) == 1 and f"is now {new}" in said[0], said


def test_version_names_the_packages_and_the_cpu_capability(capsys):
    assert vfm.main(["--version"]) == 0
    out = capsys.readouterr().out
    assert "torch 2.13.0" in out and "numpy" in out and "CPU capability" in out and out.count("\n") == 1
    assert vfm.main(["--help"]) == 0 and "exit codes: 0 done" in capsys.readouterr().out


def test_a_refused_input_is_its_one_line_and_no_library_warning(tmp_path, capsys):
    import torch
    crafted = tmp_path / "crafted.pt"  # pickle protocol 5: torch warns of it before the weights-only load fails
    torch.save({"meta": {"kit": "vfm"}}, crafted, pickle_protocol=5)
    assert vfm.main(["eval", "-m", "sam", "--checkpoint", str(crafted), "-n", "1", "-o", str(tmp_path / "e")]) == 2
    said = capsys.readouterr().err.strip().splitlines()
    assert said == [f"vfm.py: error: {crafted} is not a readable vfm checkpoint (UnpicklingError)"]
    empty = tmp_path / "empty.jsonl"
    empty.write_text("")
    assert vfm.main(["tables", "--runs", str(empty), "--out", str(tmp_path / "t")]) == 2
    assert capsys.readouterr().err.strip().splitlines() == ["vfm.py: error: no episodes in the given runs"]
    assert not (tmp_path / "t" / "tables.md").exists() and not (tmp_path / "t" / "figure-4-1.png").exists()


def test_train_says_the_projected_wall_clock_after_its_first_updates(tmp_path, capsys):
    assert vfm.main(["train", "-m", "sam", "-c", str(SMOKE), "--updates", "40", "-w", "1", "-o", str(tmp_path)]) == 0
    said = [line for line in capsys.readouterr().err.splitlines() if line.startswith("train sam: projected ")]
    assert len(said) == 1 and "h of wall-clock to finish" in said[0] and "more than a day" not in said[0]


def test_train_without_a_config_on_a_machine_without_cuda_is_refused_before_anything_is_written(tmp_path, capsys,
                                                                                              monkeypatch):
    monkeypatch.setattr(vfm.torch.cuda, "is_available", lambda: False)
    assert vfm.main(["train", "-m", "sam-vfm-sig", "-o", str(tmp_path / "run")]) == 2
    said = capsys.readouterr().err.strip().splitlines()
    assert len(said) == 1 and "the paper's profile" in said[0] and "--config configs/cpu.toml" in said[0]
    assert not (tmp_path / "run").exists()
