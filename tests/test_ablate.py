"""ablate: a variant's runs trained, validated, chosen and gated as the shipped models are, compared against a base on
the rooms both played, in one folder whose ledger resumes after kill -9; the test rooms refused unasked."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import vfm
from conftest import run_in, same_files_but_clocks

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.toml"
# SAM-VFM-SIG without its penalty, 2 runs of 20 updates, gated on rooms 1-2 of seed 1, against RAND on those rooms
ABLATE = ["ablate", "-m", "sam-vfm-sig", "--label", "sig-no-penalty", "--set", "penalty=none", "-c", str(SMOKE),
          "--set", "train_seeds=2", "--set", "gate_episodes=2", "--updates", "20", "--base", "base", "-o", "abl",
          "--cores", "1", "-w", "1"]


def rand_base(folder: Path) -> None:
    assert run_in(folder, ["eval", "-m", "rand", "-c", str(SMOKE), "-s", "1", "-f", "1", "-n", "2", "-o", "base"]) == 0


@pytest.fixture(scope="module")
def whole(tmp_path_factory) -> Path:
    """The whole command, run once without a stop."""
    folder = tmp_path_factory.mktemp("whole")
    rand_base(folder)
    assert run_in(folder, ABLATE) == 0
    return folder


def test_ablate_trains_gates_and_compares_the_variant_in_one_folder(whole):
    out = whole / "abl"
    assert sorted(p.name for p in (out / "models").iterdir()) == ["sig-no-penalty-t1000.pt", "sig-no-penalty-t1001.pt"]
    for k in (1000, 1001):  # each run trained and chosen as a shipped one: its records shipped, its checkpoint dropped
        assert sorted(p.name for p in (out / "training" / f"sig-no-penalty-t{k}").iterdir()) == sorted(
            vfm.TrainingRun.SHIPPED)
        assert not (out / "work" / f"sig-no-penalty-t{k}" / "checkpoint.pt").exists()
    records = vfm.parse_records(out / "gate" / "sig-no-penalty-seed1" / "episodes.jsonl")
    assert [(r["method"], r["train_seed"], r["seed"], r["episode"]) for r in records] == [
        ("sig-no-penalty", k, 1, e) for k in (1000, 1001) for e in (1, 2)]  # the rooms selection never played
    verdicts = json.loads((out / "gate" / "sig-no-penalty-seed1" / "gate.json").read_text())
    assert [v["train_seed"] for v in verdicts] == [1000, 1001]
    compare = (out / "compare.md").read_text()
    assert "On rooms 1-2 of seed 1, the rooms both played (2)" in compare
    assert "GRER: SIG-NO-PENALTY - RAND = " in compare
    report = json.loads((out / "report.json").read_text())
    assert list(report["stages"]) == ["train sig-no-penalty-t1000", "train sig-no-penalty-t1001",
                                      "gate sig-no-penalty", "compare"]
    assert all(s["done"] for s in report["stages"].values())


def test_ablate_after_a_kill_9_in_its_middle_resumes_to_the_same_files(whole, tmp_path):
    rand_base(tmp_path)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, str(ROOT / "vfm.py"), *ABLATE], cwd=tmp_path, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ledger, deadline = tmp_path / "abl" / "report.json", time.monotonic() + 300
    while not (ledger.exists() and '"done": true' in ledger.read_text()) and time.monotonic() < deadline:
        time.sleep(0.05)  # until the first training is done: the second is under way
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    stages = json.loads(ledger.read_text())["stages"]
    assert [s["done"] for s in stages.values()] == [True, False, False, False]  # killed in its middle
    assert run_in(tmp_path, ABLATE) == 0
    same_files_but_clocks(whole / "abl", tmp_path / "abl")
    assert (whole / "abl" / "compare.md").read_bytes() == (tmp_path / "abl" / "compare.md").read_bytes()


def test_ablate_refuses_the_test_rooms_unasked_and_what_it_cannot_mean(tmp_path, capsys):
    for more, words in ((["--seed", "9"], "the paper's test rooms are not for tuning"),
                        (["--label", "sam-vfm-sig"], "needs a label of its own"),
                        (["-m", "rand"], "ablate trains a learned method"),
                        (["--set", "gate_episodes=0"], "nothing would evaluate the variant"),
                        ([], "no episodes file at base")):
        assert run_in(tmp_path, ABLATE + more) == 2, more
        said = capsys.readouterr().err.strip().splitlines()
        assert len(said) == 1 and words in said[0], said
    assert not (tmp_path / "abl").exists()  # refused before anything was written
