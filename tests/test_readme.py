"""The README is true to the kit: its ablation example runs as written (at smoke scale), its paths stay
inside the repository, and it stays a page a newcomer can read."""
import contextlib
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import vfm

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.toml"
README = (ROOT / "README.md").read_text()


def bash_commands(heading: str) -> list[str]:
    """The commands of the first bash block after a heading (backslash continuations joined)."""
    section = README.split(heading, 1)[1]
    block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
    return [line.strip() for line in block.replace("\\\n", " ").splitlines() if line.strip()]


def at_smoke_scale(command: str, folder: Path) -> list[str]:
    """A README command with the smoke profile for the cpu one, 2 rooms for 20, 20 updates for a
    training's 200 (an ablation's: ABLATE_AT_SMOKE_SCALE), runs/ under `folder`, artifacts/ the kit's."""
    args = shlex.split(command)
    assert args[:2] == [".venv/bin/python", "vfm.py"], command
    out = [sys.executable, str(ROOT / "vfm.py")]
    for before, arg in zip(args[1:], args[2:]):
        if arg == "configs/cpu.toml":
            arg = str(SMOKE)
        elif arg.startswith("runs/"):
            arg = str(folder / arg)
        elif arg.startswith("artifacts/"):
            arg = str(ROOT / arg)
        elif before == "-n":
            arg = "2"
        out.append(arg)
    return out + {"train": ["--updates", "20"], "ablate": ABLATE_AT_SMOKE_SCALE}.get(args[2], [])


# 2 runs of 20 updates, validated on rooms 0-19 and gated on 20-21 of seed 1 (the shipped gate's first rooms), 4 commands
ABLATE_AT_SMOKE_SCALE = ["--updates", "20", "--set", "train_seeds=2", "--set", "gate_episodes=2", "--set",
                         "select_episodes=20", "--set", "command_budget=4"]


def test_the_ablation_and_penalty_examples_run_as_written_at_smoke_scale(tmp_path):
    """The README's ablation (SAM-VFM-SIG without its penalty) and its my_penalty.py, the authors' tanh(f/2) named on
    the command line, each `ablate` at smoke scale (2 runs side by side in child processes, validated and chosen,
    gated on rooms 20-21 of seed 1 in spawned workers, compared with the shipped models' gate there), then tabled."""
    section = README.split("### Your ablation, your penalty", 1)[1].split("\n### ", 1)[0]
    (penalty,) = re.findall(r"```python\n(.*?)```", section, re.S)
    blocks = [[line.strip() for line in b.replace("\\\n", " ").splitlines() if line.strip()]
              for b in re.findall(r"```bash\n(.*?)```", section, re.S)]
    assert [len(b) for b in blocks] == [1, 2]
    with contextlib.chdir(tmp_path):  # (my_penalty.py is relative to where the user stands)
        (tmp_path / "my_penalty.py").write_text(penalty)
        here = ["--cores", "1", "-w", "1"]  # the first in this process; the penalty's stages side by side
        for command, more in [(blocks[0][0], here)] + [(c, []) for c in blocks[1]]:
            assert vfm.main(at_smoke_scale(command, tmp_path)[2:] + more) == 0, command
    runs, digest = tmp_path / "runs", vfm.file_digest(tmp_path / "my_penalty.py")
    for k in (1000, 1001):  # each run's resolved config: the file's hash where the penalty is code
        for label, line in (("sig-tanh", f'penalty_sha256 = "{digest}"'), ("sig-no-penalty", 'penalty = "none"')):
            assert line in (runs / label / "training" / f"{label}-t{k}" / "config.toml").read_text()
    source = json.loads((runs / "sig-tanh" / "gate" / "sig-tanh-seed1" / "source.json").read_text())
    assert source["penalty"] == {"file": "my_penalty.py:tanh_half", "sha256": digest}
    for label in ("sig-tanh", "sig-no-penalty"):
        compared = (runs / label / "compare.md").read_text()
        assert "On rooms 20-21 of seed 1, the rooms both played (2)" in compared
        assert f"GRER: {label.upper()} - SAM-VFM-SIG = " in compared
    tables = (runs / "penalties" / "tables.md").read_text()
    for row in ("SIG-TANH \\| 2 \\| 4", "SIG-NO-PENALTY \\| 2 \\| 4", "SAM-VFM-SIG \\| 5 \\| 500"):
        assert re.search(rf"^\\| {row} \\|", tables, re.M), row


def test_no_project_file_names_a_path_outside_the_repository():
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True).stdout.split()
    if not tracked:  # not a git checkout (an unpacked copy): the files on disk
        tracked = [str(p.relative_to(ROOT)) for p in ROOT.rglob("*") if p.is_file() and ".venv" not in p.parts]
    texts = [p for p in tracked if p.endswith((".py", ".md", ".toml", ".txt", "Makefile", "Dockerfile", "run"))]
    outside = [p for p in texts if re.search(r"\.\./shared|/work/|/tmp/", (ROOT / p).read_text(errors="replace"))
               and p != "tests/test_readme.py"]
    assert outside == []


def test_the_readme_is_a_page_that_leads_with_the_kit_and_links_the_record():
    lines = README.splitlines()
    assert len(lines) <= 300
    headings = [l for l in lines if l.startswith("## ")]
    assert headings[:3] == ["## Set up and run", "## Results", "## Commands"]
    assert "](artifacts/README.md)" in README and (ROOT / "artifacts" / "README.md").is_file()
    for target in re.findall(r"\]\(([^)#]+)\)", README):  # every picture and link resolves
        assert (ROOT / target).exists(), target


def readme_command_lines() -> list[str]:
    """Every command of every bash block (continuations joined, `&&` chains split, comments dropped)."""
    lines = []
    for block in re.findall(r"```bash\n(.*?)```", README, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            lines += [part.strip() for part in line.split("#", 1)[0].split("&&") if part.strip()]
    return lines


def test_every_readme_command_names_a_kit_command_and_only_options_it_takes():
    """The long runs are not run here: each line's command and options are checked against vfm.py's own
    (the ablation's lines run above), `make` targets against the Makefile."""
    import typer
    commands = typer.main.get_command(vfm.app).commands
    targets = set(re.findall(r"^([\w-]+):", (ROOT / "Makefile").read_text(), re.M))
    checked = 0
    for line in readme_command_lines():
        args = shlex.split(line)
        if args[0] == "make":
            assert set(a for a in args[1:] if "=" not in a) <= targets, line
        elif args[:2] == [".venv/bin/python", "vfm.py"] or args[:2] == ["docker", "run"]:
            rest = args[2:] if args[0] != "docker" else args[args.index("vfm") + 1:]
            if rest in (["--help"], ["--version"]):
                continue
            params = {o for p in commands[rest[0]].params for o in p.opts} | {"--help"}
            options = {a.split("=", 1)[0] for a in rest[1:] if a.startswith("-")}
            assert options <= params, f"{line}: {sorted(options - params)}"
            checked += 1
        else:  # the few lines that are not the kit's: Ray's own CLI, docker build, pip
            assert args[0] in (".venv/bin/ray", "docker", "python3.11", ".venv/bin/pip"), line
    assert checked >= 15


def test_the_agent_example_trains_an_sb3_dqn_and_evaluates_compares_it_through_eval_agent_as_written(tmp_path, capsys):
    """The README's agent block at smoke scale: its DQN trained and saved, its my_agent.py written as shown, its
    three lines run (2 rooms for 20, and a 40-command budget), the agent's records compared with RAND's."""
    section = README.split("### Use the environment from another library", 1)[1].split("\n### ", 1)[0]
    train, agent = re.findall(r"```python\n(.*?)```", section, re.S)
    with contextlib.chdir(tmp_path):
        exec(compile(train, "README example", "exec"), {})
        (tmp_path / "my_agent.py").write_text(agent)
        lines = re.search(r"```bash\n(.*?)```", section, re.S).group(1).strip().splitlines()
        assert len(lines) == 3
        for line in lines:
            args = at_smoke_scale(line, tmp_path)[2:]
            assert vfm.main(args + (["--budget", "40"] if args[0] == "eval" else [])) == 0, line
    records = [json.loads(l) for l in (tmp_path / "runs" / "sb3-seed1" / "episodes.jsonl").read_text().splitlines()]
    assert [(r["method"], r["train_seed"], r["episode"]) for r in records] == [("sb3-dqn", None, 0), ("sb3-dqn", None, 1)]
    assert "GRER: SB3-DQN - RAND = " in capsys.readouterr().out
