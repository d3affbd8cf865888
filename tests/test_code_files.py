"""Code from files: a revisit penalty of your own (--set penalty=FILE.py:NAME) runs wherever the kit plays, its file's
SHA-256 beside the run; code named only in a config file or a run folder (a downloaded model's) never runs unasked,
and a file that changed since a run recorded it is refused by name."""
import json
import os
import shutil
import textwrap
from pathlib import Path

import numpy as np
import pytest

import vfm

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.toml"

PENALTY = '''
import os
from pathlib import Path

import numpy as np

if os.environ.get("VFM_TEST_MARKER"):  # proof that this file ran: it leaves a mark when imported
    Path(os.environ["VFM_TEST_MARKER"]).write_text("imported")


def tanh_half(f, room_px, new_px):
    return float(np.sum(np.tanh(f / 2)))


def boom(f, room_px, new_px):
    raise RuntimeError("my penalty broke")


def not_a_number(f, room_px, new_px):
    return float("nan")


def a_numpy_scalar(f, room_px, new_px):
    return np.float32(f.sum())
'''


def penalty_file(folder: Path) -> Path:
    path = folder / "my_penalty.py"
    path.write_text(textwrap.dedent(PENALTY))
    return path


def test_your_penalty_is_called_as_a_built_in_one_and_its_failures_are_one_line(tmp_path):
    spec = f"{penalty_file(tmp_path)}:tanh_half"
    f = np.array([2, 3, 7], np.uint16)
    assert vfm.revisit_penalty(spec, f, 147456) == pytest.approx(np.tanh(1) + np.tanh(1.5) + np.tanh(3.5))
    with pytest.raises(vfm.PluginError, match=rf"RuntimeError: my penalty broke \({tmp_path}.*my_penalty.py:\d+\)"):
        vfm.revisit_penalty(f"{tmp_path / 'my_penalty.py'}:boom", f, 100)
    with pytest.raises(vfm.PluginError, match="returned nan for 3 re-seen px; expected a finite number"):
        vfm.revisit_penalty(f"{tmp_path / 'my_penalty.py'}:not_a_number", f, 100)
    assert vfm.revisit_penalty(f"{tmp_path / 'my_penalty.py'}:a_numpy_scalar", f, 100) == 12.0  # (any real scalar)


def test_a_penalty_file_without_the_function_is_refused_before_anything_is_written(tmp_path, capsys):
    spec = f"{penalty_file(tmp_path)}:tanh"
    assert vfm.main(["train", "-m", "sam-vfm-sig", "-c", str(SMOKE), "--set", f"penalty={spec}", "--updates", "20",
                     "-o", str(tmp_path / "run")]) == 2
    said = capsys.readouterr().err.strip().splitlines()
    assert said == [f"vfm.py: error: penalty {spec}: {tmp_path / 'my_penalty.py'} defines no callable 'tanh'"], said
    assert not (tmp_path / "run").exists()


def test_a_penalty_named_on_the_command_line_is_hashed_into_config_and_source(tmp_path):
    spec = f"{penalty_file(tmp_path)}:tanh_half"
    cfg = vfm.load_config(SMOKE, "sam-vfm-sig", {"penalty": spec, "label": "sig-tanh"})
    assert cfg.penalty_sha256 == vfm.file_digest(tmp_path / "my_penalty.py")
    assert f'penalty_sha256 = "{cfg.penalty_sha256}"' in vfm.config_to_toml(cfg)
    assert "penalty_sha256" not in vfm.config_to_toml(vfm.load_config(SMOKE, "sam-vfm-sig"))  # (older files stay)
    out = tmp_path / "eval"
    assert vfm.main(["eval", "-m", "rand", "-c", str(SMOKE), "--set", f"penalty={spec}", "-s", "1", "-n", "1",
                     "--budget", "6", "-o", str(out)]) == 0
    assert json.loads((out / "source.json").read_text())["penalty"] == {"file": spec, "sha256": cfg.penalty_sha256}
    with pytest.raises(vfm.KitError, match="penalty_sha256 is the kit's record"):
        vfm.load_config(SMOKE, "rand", {"penalty": spec, "penalty_sha256": "0" * 64})
    with pytest.raises(vfm.KitError, match="choose from sigmoid, .*, or FILE.py:NAME"):
        vfm.load_config(SMOKE, "rand", {"penalty": "tanh"})


def test_your_penalty_runs_in_spawned_workers_and_its_error_comes_back_as_one_line(tmp_path, capsys):
    spec = f"{penalty_file(tmp_path)}:boom"
    argv = ["eval", "-m", "rand", "-c", str(SMOKE), "--set", f"penalty={spec}", "-s", "1", "-n", "2", "--budget", "6"]
    assert vfm.main(argv + ["-w", "2", "-o", str(tmp_path / "two")]) == 1  # each worker imported it and called it
    said = capsys.readouterr().err.strip().splitlines()
    assert len(said) == 1 and said[0].startswith(f"vfm.py: error: penalty {spec}: RuntimeError: my penalty broke ("), \
        said
    assert (tmp_path / "two" / "episodes.jsonl").read_text() == ""  # (no record was whole)


def downloaded_model(tmp_path: Path) -> tuple[Path, Path]:
    """A trained model's folder as a download holds it: model.pt beside a config.toml whose penalty names a file."""
    spec = f"{penalty_file(tmp_path)}:tanh_half"
    run = tmp_path / "run"
    assert vfm.main(["train", "-m", "sam-vfm-sig", "-c", str(SMOKE), "--updates", "20", "--set", f"penalty={spec}",
                     "--set", "label=sig-tanh", "-w", "1", "-o", str(run)]) == 0
    download = tmp_path / "download"
    download.mkdir()
    for name in ("model.pt", "config.toml"):
        shutil.copy(run / name, download / name)
    return run, download


def test_code_a_run_folder_names_is_refused_unasked_and_a_changed_file_by_name(tmp_path, capsys, monkeypatch):
    run, download = downloaded_model(tmp_path)
    vfm.penalty_function.cache_clear()  # (this process imported it to train: as a fresh one, it has not)
    marker = tmp_path / "marker"
    monkeypatch.setenv("VFM_TEST_MARKER", str(marker))
    play = ["eval", "-m", "sam-vfm-sig", "--checkpoint", str(download / "model.pt"), "-s", "1", "-n", "1",
            "--budget", "6", "-o", str(tmp_path / "e")]
    capsys.readouterr()
    assert vfm.main(play) == 2  # no --config: the model's own config.toml, which names code
    said = capsys.readouterr().err.strip().splitlines()[-1]
    assert said.startswith(f"vfm.py: error: {download / 'config.toml'}: penalty = ") and "--allow-code" in said, said
    assert not marker.exists() and not (tmp_path / "e").exists()  # nothing ran, nothing was written
    gif = str(tmp_path / "g.gif")
    for argv in (["render", "-m", "sam-vfm-sig", "--checkpoint", str(download / "model.pt"), "-o", gif],
                 ["train", "-m", "sam-vfm-sig", "-o", str(run)]):  # a resume names no code either
        assert vfm.main(argv) == 2 and "--allow-code" in capsys.readouterr().err
    assert not marker.exists()
    assert vfm.main(play + ["--allow-code"]) == 0 and marker.read_text() == "imported"
    with open(tmp_path / "my_penalty.py", "a") as fh:
        fh.write("# changed\n")
    assert vfm.main(play + ["--allow-code"]) == 2  # the file is not the one the model was trained with
    said = capsys.readouterr().err.strip().splitlines()[-1]
    assert said.startswith(f"vfm.py: error: {tmp_path / 'my_penalty.py'} changed since {download / 'config.toml'} "
                           "recorded it"), said


def test_a_changed_agent_file_is_refused_on_resume_by_name(tmp_path, capsys):
    agent = tmp_path / "agent.py"
    agent.write_text("def make(cfg, device):\n    class A:\n        def act(self, o, m):\n"
                     "            return int(m.nonzero()[0][0])\n    return A()\n")
    argv = ["eval", "-m", "rand", "-c", str(SMOKE), "--agent", f"{agent}:make", "--label", "first", "-s", "1",
            "--budget", "6", "-o", str(tmp_path / "e")]
    assert vfm.main(argv + ["-n", "1"]) == 0
    agent.write_text(agent.read_text() + "# changed\n")
    capsys.readouterr()
    assert vfm.main(argv + ["-n", "2"]) == 2
    said = capsys.readouterr().err.strip().splitlines()
    assert len(said) == 1 and f"{agent} changed since {tmp_path / 'e' / 'source.json'} recorded it" in said[0], said
    assert len((tmp_path / "e" / "episodes.jsonl").read_text().splitlines()) == 1  # what was played stays


def test_shifts_over_a_run_whose_config_names_code_needs_allow_code(tmp_path, capsys, monkeypatch):
    """`shifts` plays a finished run with its own configs: code one of them names runs only with --allow-code."""
    spec = f"{penalty_file(tmp_path)}:tanh_half"
    base = tmp_path / "base"
    assert vfm.main(["eval", "-m", "rand", "-c", str(SMOKE), "--set", f"penalty={spec}", "-s", "9", "-n", "1",
                     "--budget", "6", "-o", str(base / "rand-seed9")]) == 0
    vfm.penalty_function.cache_clear()
    marker = tmp_path / "marker"
    monkeypatch.setenv("VFM_TEST_MARKER", str(marker))
    shifts = ["shifts", "--from", str(base), "-o", str(tmp_path / "s"), "--shift", "dense", "-n", "1", "-w", "1"]
    capsys.readouterr()
    assert vfm.main(shifts) == 2 and "--allow-code" in capsys.readouterr().err.strip().splitlines()[-1]
    assert not marker.exists() and not (tmp_path / "s").exists()
    assert vfm.main(shifts + ["--allow-code"]) == 0 and (tmp_path / "s" / "dense" / "rand" / "episodes.jsonl").exists()
