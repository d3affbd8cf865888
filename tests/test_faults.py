"""Faults of the machine and of habits: one process per run folder, no duplicate records, OS errors
as one line with no torn file, SIGTERM saves like Ctrl-C."""
import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import vfm

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.toml"


def cli(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(ROOT / "vfm.py"), *args], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def finish(p: subprocess.Popen, timeout: float = 300) -> tuple[int, str]:
    _, stderr = p.communicate(timeout=timeout)
    return p.returncode, stderr


@pytest.fixture
def tiny(tmp_path) -> Path:
    path = tmp_path / "tiny.toml"
    path.write_text("command_budget = 40\nobstacles_max = 8\n")
    return path


def test_two_evals_started_together_on_one_folder_one_is_refused(tmp_path, tiny):
    out = tmp_path / "run"
    args = ("eval", "-m", "rand", "-n", "8", "-s", "4", "-o", str(out), "-c", str(tiny))
    first, second = cli(*args), cli(*args)
    results = sorted([finish(first), finish(second)])
    assert [rc for rc, _ in results] == [0, 2]
    refusal = results[1][1].strip()
    assert len(refusal.splitlines()) == 1 and str(out) in refusal and "in use by process" in refusal
    records = vfm.parse_records(out / "episodes.jsonl")
    assert [r["episode"] for r in records] == list(range(8))  # every room once


def test_a_held_folder_refuses_eval_train_reproduce_and_paper_tables_naming_the_holder(tmp_path, tiny):
    out = tmp_path / "held"
    with vfm.hold_run_dir(out):
        runs = [cli("eval", "-m", "rand", "-n", "1", "-o", str(out), "-c", str(tiny)),
                cli("train", "-m", "sam", "-c", str(SMOKE), "-o", str(out)),
                cli("reproduce", "-c", str(SMOKE), "-o", str(out), "--work", str(tmp_path / "work")),
                cli("paper-tables", "-c", str(SMOKE), "-o", str(out), "-n", "1")]
        for p in runs:
            rc, stderr = finish(p)
            assert rc == 2 and f"in use by process {os.getpid()}" in stderr and len(stderr.strip().splitlines()) == 1
    # the holder gone (here: the with block; a killed holder: the OS), the folder is free again
    rc, stderr = finish(cli("eval", "-m", "rand", "-n", "1", "-o", str(out), "-c", str(tiny)))
    assert rc == 0, stderr


def test_a_folder_is_held_once_even_within_one_process(tmp_path):
    """One lock per folder: a second hold in the same process is refused like any other holder's (so a
    function that writes a folder never sits inside another that holds it)."""
    with vfm.hold_run_dir(tmp_path / "run"):
        with pytest.raises(vfm.KitError, match=f"in use by process {os.getpid()}"):
            with vfm.hold_run_dir(tmp_path / "run"):
                pass


def test_a_crashed_holder_leaves_no_stale_lock(tmp_path):
    out = tmp_path / "run"
    code = f"import sys; sys.path.insert(0, {str(ROOT)!r}); import vfm, os\n" \
           f"from pathlib import Path\nwith vfm.hold_run_dir(Path({str(out)!r})): os._exit(9)"
    assert subprocess.run([sys.executable, "-c", code], timeout=120).returncode == 9
    with vfm.hold_run_dir(out):  # taken at once: the dead process's lock went with it
        assert (out / ".lock").exists()


def test_records_that_repeat_a_room_are_refused_naming_both_lines(tmp_path):
    rec = {"method": "rand", "seed": 9, "episode": 0, "found": True, "failed": False, "commands": 3,
           "explored_px": 10, "distance_m": 1.0, "grer": 1.0, "ce": 10.0, "pe": 5.0, "stuck_streak": 1}
    path = tmp_path / "episodes.jsonl"
    path.write_text("\n".join(json.dumps(r) for r in (rec, {**rec, "episode": 1}, rec)) + "\n")
    with pytest.raises(vfm.KitError, match=r"episodes\.jsonl:3: repeats line 1 \(rand seed 9 episode 0\)"):
        vfm.parse_records(path)
    rc, stderr = finish(cli("tables", "--runs", str(path), "-o", str(tmp_path / "tables")))
    assert rc == 2 and "repeats line 1" in stderr and not (tmp_path / "tables" / "tables.md").exists()
    # the same room in a shifted world is another row's record, not a repeat
    path.write_text("\n".join(json.dumps(r) for r in (rec, {**rec, "shift": "dense"})) + "\n")
    by_row, _ = vfm.load_runs([path])
    assert sorted(by_row) == ["rand", "rand@dense"] and all(len(v) == 1 for v in by_row.values())
    path.write_text("\n".join(json.dumps(r) for r in (rec, {**rec, "shift": "dense"}, {**rec, "shift": "dense"})) + "\n")
    with pytest.raises(vfm.KitError, match=r"episodes\.jsonl:3: repeats line 2 \(rand@dense seed 9 episode 0\)"):
        vfm.parse_records(path)


def test_a_full_disk_while_appending_a_record_is_one_line_and_leaves_no_torn_line(tmp_path, tiny, monkeypatch, capsys):
    out = tmp_path / "run"
    real_write, calls = os.write, []

    def write(fd: int, data) -> int:  # the second record: half of it fits, then the disk is full
        if os.readlink(f"/proc/self/fd/{fd}").endswith("episodes.jsonl"):
            calls.append(1)
            if len(calls) == 2:
                return real_write(fd, bytes(data[: len(data) // 2]))
            if len(calls) == 3:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(fd, data)

    monkeypatch.setattr(vfm.os, "write", write)
    args = ["eval", "-m", "rand", "-n", "3", "-s", "4", "-o", str(out), "-c", str(tiny)]
    assert vfm.main(args) == 1
    stderr = capsys.readouterr().err  # progress lines, then the one line that says what went wrong
    assert stderr.strip().splitlines()[-1] == f"vfm.py: error: {out / 'episodes.jsonl'}: No space left on device"
    assert "Traceback" not in stderr and stderr.count("error") == 1
    assert (out / "episodes.jsonl").read_text().count("\n") == 1  # the whole first record, nothing torn
    monkeypatch.setattr(vfm.os, "write", real_write)
    assert vfm.main(args) == 0  # space again: it resumes where it stopped
    clean = tmp_path / "clean"
    assert vfm.main([*args[:-4], "-o", str(clean), "-c", str(tiny)]) == 0
    assert (out / "episodes.jsonl").read_text() == (clean / "episodes.jsonl").read_text()


def test_a_full_disk_while_logging_a_training_is_one_line_and_leaves_train_jsonl_whole(tmp_path, monkeypatch, capsys):
    """train.jsonl gets whole lines as records do: half a line that fits before the disk fills is cut back
    off, so curves reads it and a rerun with space again logs what a clean run logs."""
    from conftest import train_log_without_clock
    real_write, calls = os.write, []

    def write(fd: int, data) -> int:  # the second line: half of it fits, then the disk is full
        if os.readlink(f"/proc/self/fd/{fd}").endswith("train.jsonl"):
            calls.append(1)
            if len(calls) == 2:
                real_write(fd, bytes(data[: len(data) // 2]))
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(fd, data)

    args = ["train", "-m", "st-com", "-c", str(SMOKE), "--set", "total_updates=60", "--set", "learning_starts=8"]
    monkeypatch.setattr(vfm.os, "write", write)
    assert vfm.main([*args, "-o", str(tmp_path / "run")]) == 1
    log = tmp_path / "run" / "train.jsonl"
    assert capsys.readouterr().err.strip().splitlines()[-1] == f"vfm.py: error: {log}: No space left on device"
    assert log.read_bytes().count(b"\n") == 1 and log.read_bytes().endswith(b"\n")  # the first line, whole
    assert [json.loads(line)["kind"] for line in log.read_text().splitlines()] == ["health"]
    monkeypatch.setattr(vfm.os, "write", real_write)
    assert vfm.main([*args, "-o", str(tmp_path / "run")]) == 0  # space again: the rerun goes on
    assert vfm.main([*args, "-o", str(tmp_path / "clean")]) == 0
    assert train_log_without_clock(log) == train_log_without_clock(tmp_path / "clean" / "train.jsonl")


def test_a_write_the_disk_refuses_while_writing_a_gif_is_one_line_with_no_traceback_and_no_file(tmp_path):
    """The fault is the kernel's, at the file's own write (a 20 kB file-size limit: EFBIG, as a full disk
    gives ENOSPC), in a process of its own, so a GIF writer left open would speak from its finaliser."""
    import resource

    def limit_file_size() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))

    gif = tmp_path / "room.gif"
    p = subprocess.run([sys.executable, str(ROOT / "vfm.py"), "render", "-m", "rand", "-o", str(gif),
                        "--budget", "5", "--max-frames", "4"], cwd=ROOT, text=True, capture_output=True,
                       preexec_fn=limit_file_size, timeout=300)
    assert p.returncode == 1
    assert p.stderr.strip().splitlines() == [f"vfm.py: error: {gif}: File too large"]
    assert list(tmp_path.iterdir()) == []  # neither the GIF nor its temp file
    p = subprocess.run([sys.executable, str(ROOT / "vfm.py"), "render", "-m", "rand", "-o", str(gif),
                        "--budget", "5", "--max-frames", "4"], cwd=ROOT, text=True, capture_output=True, timeout=300)
    assert p.returncode == 0 and gif.stat().st_size > 20_000  # the limit was what stopped it


def test_tables_into_a_folder_that_cannot_exist_is_one_line(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    records = ROOT / "tests" / "data" / "authors-eval-seed9.jsonl"
    assert vfm.main(["tables", "--runs", str(records), "-o", str(blocker / "tables")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(blocker / "tables") in err[0]


def most_updates(log: Path) -> int:
    """The highest update count a train.jsonl has logged so far (0 before it has any)."""
    if not log.exists():
        return 0
    counts = [json.loads(line).get("updates", 0) for line in log.read_text().splitlines() if line.endswith("}")]
    return max(counts, default=0)


def test_sigterm_during_training_saves_the_current_update_and_resume_matches_a_straight_run(tmp_path):
    profile = tmp_path / "profile.toml"
    profile.write_text(SMOKE.read_text().replace("total_updates = 200", "total_updates = 80")
                       .replace("checkpoint_every = 100", "checkpoint_every = 1000"))
    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    assert vfm.main(["train", "-m", "sam-vfm-sig", "-c", str(profile), "-o", str(straight), "-w", "1"]) == 0
    p = cli("train", "-m", "sam-vfm-sig", "-c", str(profile), "-o", str(stopped), "-w", "1")
    log = stopped / "train.jsonl"
    deadline = time.monotonic() + 240
    while most_updates(log) < 10 and time.monotonic() < deadline:
        time.sleep(0.05)  # wait until it is well into its updates
    p.send_signal(signal.SIGTERM)
    rc, stderr = finish(p)
    assert rc == 143, stderr
    saved = torch.load(stopped / "checkpoint.pt", weights_only=True)["updates"]
    assert 0 < saved < 80 and f"interrupted at update {saved}" in stderr  # no periodic save before 1000
    rc, stderr = finish(cli("train", "-m", "sam-vfm-sig", "-c", str(profile), "-o", str(stopped), "-w", "1"))
    assert rc == 0, stderr
    a = torch.load(straight / "checkpoint.pt", weights_only=True)["model"]
    b = torch.load(stopped / "checkpoint.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_sigterm_during_eval_keeps_whole_records_and_the_rerun_resumes(tmp_path, tiny):
    out, clean = tmp_path / "run", tmp_path / "clean"
    args = ("eval", "-m", "rand", "-n", "8", "-s", "4", "-c", str(tiny), "-w", "2")
    p = cli(*args, "-o", str(out))
    records = out / "episodes.jsonl"
    deadline = time.monotonic() + 240
    while not (records.exists() and records.read_text().count("\n") >= 2) and time.monotonic() < deadline:
        time.sleep(0.02)
    p.send_signal(signal.SIGTERM)
    rc, stderr = finish(p)
    assert rc == 143 and "terminated" in stderr
    text = records.read_text()
    assert text.endswith("\n") and 2 <= text.count("\n") < 8  # whole lines only, stopped early
    assert finish(cli(*args, "-o", str(out)))[0] == 0
    assert finish(cli(*args, "-o", str(clean)))[0] == 0
    assert records.read_text() == (clean / "episodes.jsonl").read_text()
