"""The reproduce pipeline on the smoke profile, its resumption, and the Docker image's recipe."""
import json
import re
import shutil
import time
from pathlib import Path

import vfm

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.toml"


def test_reproduce_writes_everything_and_a_rerun_skips_finished_stages(tmp_path, capsys):
    out, work = tmp_path / "art", tmp_path / "work"
    args = ["reproduce", "--config", str(SMOKE), "--out", str(out), "--work", str(work), "--episodes", "2",
            "--workers", "1", "--updates", "3", "--budget", "12", "--set", "train_seeds=2"]
    assert vfm.main(args) == 0
    runs = [f"{m}-t{k}" for m in vfm.LEARNED_METHODS for k in (1000, 1001)]  # two training runs per method
    assert sorted(p.stem for p in (out / "models").glob("*.pt")) == sorted(runs)
    for m in vfm.METHODS:
        lines = [json.loads(l) for l in (out / f"{m}-seed9" / "episodes.jsonl").read_text().splitlines()]
        seeds = [1000, 1000, 1001, 1001] if m in vfm.LEARNED_METHODS else [None, None]
        assert [r["train_seed"] for r in lines] == seeds
        assert (out / "gifs" / f"{m}.gif").stat().st_size > 1000
    for name in ("tables.md", "tables.csv", "figure-4-1.png", "training-curves.png"):
        assert (out / name).stat().st_size > 100
    for run in runs:  # the training logs ship with the artifacts, identical to the run's
        assert (out / "training" / run / "train.jsonl").read_bytes() == (work / run / "train.jsonl").read_bytes()
    report = json.loads((out / "report.json").read_text())
    assert all(s["done"] for s in report["stages"].values()) and len(report["stages"]) == 8 + 6 + 1 + 6 + 1
    assert report["packages"]["torch"].startswith("2.13.0") and set(report["config_sha256"]) == set(vfm.METHODS)
    tables = (out / "tables.md").read_bytes()
    capsys.readouterr()
    t = time.perf_counter()
    assert vfm.main(args) == 0
    assert time.perf_counter() - t < 20
    assert capsys.readouterr().err.count("[done]") == len(report["stages"])
    assert (out / "tables.md").read_bytes() == tables


def test_an_interrupted_stage_resumes(tmp_path, monkeypatch):
    out, work = tmp_path / "art", tmp_path / "work"
    args = ["reproduce", "--config", str(SMOKE), "--out", str(out), "--work", str(work), "--episodes", "3",
            "--workers", "1", "--updates", "2", "--budget", "10"]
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
