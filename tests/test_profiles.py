"""A model plays with the config it was trained with unless --config says otherwise; a resumed training
keeps its own; a model that does not fit the given config names the profile that builds it."""
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import vfm

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.toml"
SHIPPED = Path("artifacts/models/sam-vfm-sig-t1000.pt")  # as a user types it, from the kit's folder


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "vfm.py"), *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)


def test_a_shipped_model_evaluates_with_its_own_profile_and_replays_its_seed9_record(tmp_path):
    out = tmp_path / "eval"
    p = run("eval", "-m", "sam-vfm-sig", "--checkpoint", str(SHIPPED), "-n", "1", "-o", str(out))
    assert p.returncode == 0, p.stderr
    profile = Path("artifacts/training/sam-vfm-sig-t1000/config.toml")
    assert f"no --config: using {profile}" in p.stderr  # said in one line
    assert (out / "config.toml").read_text() == (ROOT / profile).read_text()
    record = json.loads((out / "episodes.jsonl").read_text())
    shipped = json.loads((ROOT / "artifacts/sam-vfm-sig-seed9/episodes.jsonl").read_text().splitlines()[0])
    assert {k: record[k] for k in shipped} == shipped  # room 0 of seed 9, as the final run played it


def test_a_shipped_model_renders_with_its_own_profile(tmp_path):
    gif = tmp_path / "room0.gif"
    p = run("render", "-m", "sam-vfm-sig", "--checkpoint", str(SHIPPED), "-o", str(gif), "--max-frames", "4")
    assert p.returncode == 0, p.stderr
    shipped = json.loads((ROOT / "artifacts/sam-vfm-sig-seed9/episodes.jsonl").read_text().splitlines()[0])
    assert f"found after {shipped['commands']} commands, GRER {shipped['grer']:.3f}" in p.stdout  # room 0 of seed 9
    assert gif.stat().st_size > 0


def test_with_a_config_given_a_mismatch_stays_one_line_naming_the_profile_to_pass(tmp_path):
    p = run("eval", "-m", "sam-vfm-sig", "--checkpoint", str(SHIPPED), "-n", "1", "-o", str(tmp_path / "e"),
            "-c", "configs/paper.toml")
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1
    assert "holds a sam-vfm-sig network (net_width=16, net_input_px=32, head_leak=0.01)" in lines[0]
    assert lines[0].endswith("pass --config configs/cpu.toml")
    assert not (tmp_path / "e" / "episodes.jsonl").exists()


def test_a_model_of_another_method_or_profile_is_refused_in_one_line(tmp_path):
    p = run("eval", "-m", "sam-vfm", "--checkpoint", str(SHIPPED), "-n", "1", "-o", str(tmp_path / "e"))
    assert p.returncode == 2 and p.stderr.strip().splitlines() == [
        "vfm.py: error: artifacts/training/sam-vfm-sig-t1000/config.toml is the config of a sam-vfm-sig run, "
        "not of sam-vfm"]
    # a model whose folder holds no config: the paper's defaults, and the profile that fits is named
    alone = tmp_path / "alone" / "m.pt"
    alone.parent.mkdir()
    alone.write_bytes((ROOT / SHIPPED).read_bytes())
    p = run("eval", "-m", "sam-vfm-sig", "--checkpoint", str(alone), "-n", "1", "-o", str(tmp_path / "f"))
    assert p.returncode == 2 and p.stderr.strip().endswith("pass --config configs/cpu.toml")


def test_models_of_two_profiles_in_one_eval_are_refused(tmp_path):
    run_dir = tmp_path / "other"
    (run_dir / "models").mkdir(parents=True)
    (run_dir / "model.pt").write_bytes((ROOT / "artifacts/models/sam-vfm-sig-t1001.pt").read_bytes())
    saved = (ROOT / "artifacts/training/sam-vfm-sig-t1001/config.toml").read_text()
    (run_dir / "config.toml").write_text(saved.replace("eval_epsilon = 0.01", "eval_epsilon = 0.05"))
    p = run("eval", "-m", "sam-vfm-sig", "--checkpoint", str(SHIPPED), "--checkpoint", str(run_dir / "model.pt"),
            "-n", "1", "-o", str(tmp_path / "e"))
    assert p.returncode == 2 and "was not trained with the profile of" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


def test_training_resumed_without_a_config_keeps_the_runs_own(tmp_path):
    out = tmp_path / "run"

    def start(*extra: str) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, str(ROOT / "vfm.py"), "train", "-m", "sam", "-o", str(out), *extra],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)

    def interrupt_after_new_lines(proc: subprocess.Popen, lines_before: int) -> str:
        deadline = time.time() + 180
        log = out / "train.jsonl"
        while time.time() < deadline and (not log.exists() or len(log.read_text().splitlines()) <= lines_before):
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=120)
        assert proc.returncode == 130, stderr
        return stderr

    interrupt_after_new_lines(start("-c", str(SMOKE), "--updates", "100000"), 0)
    saved = (out / "config.toml").read_text()
    lines = len((out / "train.jsonl").read_text().splitlines())
    stderr = interrupt_after_new_lines(start(), lines)  # no --config: the paper's defaults would be refused
    assert f"no --config: resuming with {out / 'config.toml'}" in stderr and "resuming" in stderr
    assert (out / "config.toml").read_text() == saved
    assert "total_updates = 100000" in saved and "net_width = 8" in saved


def test_the_model_profile_is_found_where_the_kit_keeps_it(tmp_path):
    run_dir = tmp_path / "run"
    (run_dir / "models").mkdir(parents=True)
    (run_dir / "config.toml").write_text("x")
    assert vfm.model_profile(run_dir / "model.pt") == run_dir / "config.toml"
    assert vfm.model_profile(run_dir / "models" / "u001000.pt") == run_dir / "config.toml"
    art = tmp_path / "art"
    (art / "models").mkdir(parents=True)
    (art / "training" / "sam-t1003").mkdir(parents=True)
    (art / "training" / "sam-t1003" / "config.toml").write_text("x")
    assert vfm.model_profile(art / "models" / "sam-t1003.pt") == art / "training" / "sam-t1003" / "config.toml"
    assert vfm.model_profile(art / "models" / "sam-t1004.pt") is None


def test_a_field_has_at_most_one_role_and_the_checks_follow_the_roles():
    """Which fields name a run, tell its runs apart, shape its network or only the pipeline (the rest are
    what a run learns and plays): a checkpoint fits a config that differs from its own in anything but
    the network, its meta lists the network fields in the order shipped models hold them, and a scale
    point's design lists no name, run or pipeline field."""
    roles = [k for fields in vfm.FIELD_ROLES.values() for k in fields]
    fields = [f.name for f in vfm.dataclasses.fields(vfm.Config)]
    assert len(roles) == len(set(roles)) and set(roles) < set(fields)  # each field in one role at most
    assert set(vfm.META_NETWORK) == set(vfm.fields_of("network")) | {"channels", "n_actions"}
    shipped = vfm.torch.load(ROOT / "artifacts" / "models" / "sam-t1000.pt", weights_only=True)["meta"]
    assert list(shipped) == ["kit", "format", "method", *vfm.META_NETWORK, "train_seed"]  # the saved order
    base = vfm.load_config(ROOT / "configs" / "cpu.toml", "sam")
    meta = vfm.net_meta(base)
    assert list(meta) == list(shipped)
    for name in (f for f in fields if f not in vfm.fields_of("network")):
        value = getattr(base, name)
        change = {bool: lambda v: not v, int: lambda v: v + 1, float: lambda v: v * 2}.get(type(value))
        if change is not None:  # (the str fields have choices; the network's are checked below)
            assert vfm.meta_mismatch(meta, vfm.dataclasses.replace(base, **{name: change(value)})) == [], name
    assert vfm.meta_mismatch(meta, vfm.dataclasses.replace(base, net_width=32)) == ["net_width"]
    assert vfm.meta_mismatch(meta, vfm.dataclasses.replace(base, use_vfm=True)) == ["use_vfm", "channels"]
    moved = vfm.dataclasses.replace(base, train_seeds=5, gate_episodes=7, train_threads=2, shift="dense",
                                    train_seed=1003, label="x", total_updates=9)
    assert vfm.config_changes(moved, base) == ["total_updates 2000 -> 9"]


def test_a_profile_whose_select_every_is_no_multiple_of_checkpoint_every_is_refused_in_one_line(tmp_path, capfd):
    """Only checkpoints are saved models: select_every = 150 over checkpoints every 100 would validate u300
    alone (u150 is never saved), so such a profile is refused, naming both fields; multiples pass."""
    assert vfm.load_config(SMOKE, "sam", {"select_every": 200}).select_every == 200
    assert vfm.load_config(SMOKE, "sam", {"select_every": 250}).select_every == 250  # past the run: the last only
    profile = tmp_path / "odd.toml"
    profile.write_text(f'base = "{SMOKE}"\nselect_every = 150\n')
    capfd.readouterr()
    assert vfm.main(["train", "-m", "sam", "-c", str(profile), "-o", str(tmp_path / "run")]) == 2
    lines = [l for l in capfd.readouterr().err.splitlines() if l.strip()]
    assert lines == ["vfm.py: error: config field 'select_every' = 150: must be a multiple of checkpoint_every (100): "
                     "only checkpoints are saved models"]
    assert not (tmp_path / "run").exists()  # refused before anything is written
