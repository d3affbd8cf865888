import contextlib
import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import vfm  # noqa: E402


@pytest.fixture
def empty_cfg() -> vfm.Config:
    """The paper's config in a room without obstacles."""
    return vfm.load_config(None, "rand", {"obstacles_min": 0, "obstacles_max": 0})


def make_env(cfg: vfm.Config, xy=(0.0, 0.0), yaw=0.0, obstacles=(), target=(1.3, 1.3)) -> vfm.VfmEnv:
    """An env reset into a hand-made room."""
    env = vfm.VfmEnv(cfg)
    room = vfm.Room(obstacles=np.array(obstacles, float).reshape(-1, 2), target=np.array(target, float),
                    robot_xy=np.array(xy, float), robot_yaw=float(yaw))
    env.reset(seed=0, options={"room": room})
    return env


def local_action(fwd_m: float, right_m: float) -> int:
    """The spatial action whose local pixel lies fwd/right of the robot."""
    i = vfm.LOCAL_CENTRE_PX - int(round(fwd_m * vfm.PIXELS_PER_M))
    j = vfm.LOCAL_CENTRE_PX + int(round(right_m * vfm.PIXELS_PER_M))
    return i * vfm.LOCAL_PX + j


def train_log_without_clock(path: Path) -> list[dict]:
    """A train.jsonl's lines but for their wall-clock field (steps_per_s), which no rerun repeats."""
    return [{k: v for k, v in json.loads(l).items() if k != "steps_per_s"} for l in path.read_text().splitlines()]


GATHERED = ("tables.md", "tables.csv", "figure-4-1.png", "training-curves.png", "report.json")  # across methods


def same_files_but_clocks(full: Path, part: Path) -> None:
    """Every file of a run of some methods is byte for byte the file a run of all methods wrote, but
    for what a clock writes and what gathers across methods; the two ledgers list the stages they
    share in the same order and under the same machines."""
    names = sorted(str(p.relative_to(part)) for p in part.rglob("*")  # (TensorBoard names its files by the clock)
                   if p.is_file() and p.name != ".lock" and not p.name.startswith("events.out.tfevents"))
    for name in (n for n in names if n not in GATHERED):
        if name.endswith("train.jsonl"):
            assert train_log_without_clock(full / name) == train_log_without_clock(part / name), name
        else:
            assert (full / name).read_bytes() == (part / name).read_bytes(), name
    ours, theirs = (json.loads((d / "report.json").read_text()) for d in (full, part))
    assert all(s["done"] for s in theirs["stages"].values())
    assert [n for n in ours["stages"] if n in theirs["stages"]] == list(theirs["stages"])
    assert [[n for n in m["stages"] if n in theirs["stages"]] for m in ours["machines"]] == [
        m["stages"] for m in theirs["machines"]]


SMOKE_ARGS = ["reproduce", "--config", str(ROOT / "configs" / "smoke.toml"), "--out", "art", "--work", "work",
              "--episodes", "2", "--workers", "1", "--updates", "3", "--budget", "12", "--set", "train_seeds=2"]
ONE_AT_A_TIME = ["--cores", "1"]  # every stage in this process, in ledger order


def run_in(folder: Path, args: list[str]) -> int:
    """vfm.main with `folder` as the working directory (relative --out and --work, as a user types them)."""
    folder.mkdir(parents=True, exist_ok=True)
    with contextlib.chdir(folder):
        return vfm.main(args)


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory) -> Path:
    """One local smoke reproduce (every method, 2 training seeds, 3 updates, 2 rooms), one stage at a
    time, in FOLDER/art: shared by the reproduce and scale tests, which only read it (or rerun it, a no-op)."""
    folder = tmp_path_factory.mktemp("local")
    assert run_in(folder, SMOKE_ARGS + ONE_AT_A_TIME) == 0
    return folder


SHARED_FIXTURES = ("smoke_run", "ray_instance")  # built once per worker: their tests share one worker


@pytest.hookimpl(tryfirst=True)  # before xdist reads the marks
def pytest_collection_modifyitems(items):
    """Under pytest-xdist (`-n 2 --dist loadgroup`), the tests that read the shared smoke run or the
    local Ray instance go to one worker, so each is built once, as in a run on one process."""
    for item in items:
        if any(name in getattr(item, "fixturenames", ()) for name in SHARED_FIXTURES):
            item.add_marker(pytest.mark.xdist_group("shared-runs"))


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread_per_worker():
    """Two xdist workers on two cores: one torch thread each, so neither waits on the other's threads.
    (The kit sets its own threads wherever they change numbers: trainings, evaluations.)"""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        torch.set_num_threads(1)
    yield
