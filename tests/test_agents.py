"""Anyone's explorer on the kit's rooms: a plug-in agent (eval --agent SPEC --label NAME) plays the seeded rooms
of a method's world, with the records, resume and statistics of a built-in method, and bad agents are one line."""
import contextlib
import json
import textwrap
from pathlib import Path

import vfm

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.toml"

AGENT = '''
import numpy as np


class Walker:
    """The valid action farthest from the robot's own pixel, ties to a seeded random pick (reset per episode)."""

    def __init__(self, cfg, device):
        self.rng = None

    def reset(self, seed):
        self.rng = np.random.default_rng(seed)

    def act(self, observation, action_mask):
        assert observation.dtype == np.float32 and action_mask.dtype == bool
        valid = np.flatnonzero(action_mask)
        return int(self.rng.choice(valid[-8:]))


def make(cfg, device):
    return Walker(cfg, device)


def bad_action(cfg, device):
    class Bad:
        def act(self, observation, action_mask):
            return int(np.flatnonzero(~action_mask)[0])  # the first masked action
    return Bad()


def raises(cfg, device):
    class Boom:
        def act(self, observation, action_mask):
            raise RuntimeError("my agent broke")
    return Boom()
'''


def agent_file(tmp_path: Path) -> Path:
    path = tmp_path / "my_agent.py"
    path.write_text(textwrap.dedent(AGENT))
    return path


def play(tmp_path: Path, spec: str, out: str, *more: str) -> int:
    return vfm.main(["eval", "-m", "sam-vfm-sig", "-c", str(SMOKE), "--agent", spec, "--label", "walker", "-s", "1",
                     "-n", "2", "--budget", "6", "-o", str(tmp_path / out), *more])


def test_a_plug_in_agent_plays_the_seeded_rooms_as_a_method_does_with_any_number_of_workers(tmp_path):
    spec = f"{agent_file(tmp_path)}:make"
    assert play(tmp_path, spec, "one", "-w", "1") == 0 and play(tmp_path, spec, "two", "-w", "2") == 0
    one, two = (tmp_path / "one" / "episodes.jsonl").read_bytes(), (tmp_path / "two" / "episodes.jsonl").read_bytes()
    assert one == two  # the agent's reset seed comes from each episode's policy stream
    records = [json.loads(line) for line in one.splitlines()]
    assert [(r["method"], r["seed"], r["episode"], r["commands"]) for r in records] == [
        ("walker", 1, 0, records[0]["commands"]), ("walker", 1, 1, records[1]["commands"])]
    source = json.loads((tmp_path / "one" / "source.json").read_text())["models"]
    assert source == [{"train_seed": None, "agent": spec, "sha256": vfm.file_digest(agent_file(tmp_path))}]
    # its records go through the tables like any method's, beside the built-in ones
    assert vfm.main(["tables", "--runs", str(tmp_path / "one"), "--out", str(tmp_path / "t")]) == 0
    assert "| WALKER |" in (tmp_path / "t" / "tables.md").read_text()


def test_the_python_entry_point_and_a_module_spec_write_what_the_command_writes(tmp_path, monkeypatch):
    spec = f"{agent_file(tmp_path)}:make"
    assert play(tmp_path, spec, "cli", "-w", "1") == 0
    cfg = vfm.load_config(SMOKE, "sam-vfm-sig", {"command_budget": 6})
    vfm.evaluate_agent(spec, cfg, 1, 2, tmp_path / "py", "walker")
    monkeypatch.syspath_prepend(str(tmp_path))  # the same agent as an importable module
    vfm.evaluate_agent("my_agent:make", cfg, 1, 2, tmp_path / "module", "walker")
    for run in ("py", "module"):
        assert (tmp_path / run / "episodes.jsonl").read_bytes() == (tmp_path / "cli" / "episodes.jsonl").read_bytes()


def test_bad_agents_and_specs_are_one_line_and_keep_what_was_written(tmp_path, capsys):
    path = agent_file(tmp_path)
    assert play(tmp_path, f"{path}:bad_action", "bad") == 2
    said = capsys.readouterr().err.strip().splitlines()
    assert len(said) == 1 and "room 0, command 1: action" in said[0] and "not a valid action" in said[0], said
    assert play(tmp_path, f"{path}:raises", "boom") == 1
    said = capsys.readouterr().err.strip().splitlines()
    line = next(n for n, text in enumerate(path.read_text().splitlines(), 1) if "my agent broke" in text)
    assert said == [f"vfm.py: error: agent {path}:raises: RuntimeError: my agent broke ({path}:{line})"], said
    for spec, words in ((f"{path}:nothing", "defines no callable 'nothing'"), ("no_such_module_here:make", "no module"),
                        (f"{tmp_path / 'gone.py'}:make", "no file"), ("make", "expected package.module:name")):
        assert play(tmp_path, spec, "spec") == 2
        said = capsys.readouterr().err.strip().splitlines()
        assert len(said) == 1 and words in said[0], said
    assert vfm.main(["eval", "-m", "sam", "-c", str(SMOKE), "--agent", f"{path}:make", "--label", "sam", "-n", "1",
                     "-o", str(tmp_path / "named")]) == 2
    assert "names a built-in method" in capsys.readouterr().err
    assert not (tmp_path / "spec").exists() and not (tmp_path / "named").exists()


def test_an_agent_that_fails_midway_keeps_its_whole_records_and_a_rerun_resumes_after_them(tmp_path, monkeypatch):
    path = agent_file(tmp_path)
    path.write_text(path.read_text() + textwrap.dedent('''
        import os


        def flaky(cfg, device):
            walker = Walker(cfg, device)
            act = walker.act

            def failing(observation, action_mask):
                if os.environ.get("FAIL_IN_ROOM_1") and walker.rng is not None and walker.rooms >= 2:
                    raise RuntimeError("room 1 went wrong")
                return act(observation, action_mask)

            def reset(seed):
                walker.rooms = getattr(walker, "rooms", 0) + 1
                Walker.reset(walker, seed)
            walker.act, walker.reset = failing, reset
            return walker
        '''))
    spec = f"{path}:flaky"
    monkeypatch.setenv("FAIL_IN_ROOM_1", "1")
    assert play(tmp_path, spec, "run", "-w", "1") == 1
    assert [json.loads(l)["episode"] for l in (tmp_path / "run" / "episodes.jsonl").read_text().splitlines()] == [0]
    monkeypatch.delenv("FAIL_IN_ROOM_1")
    assert play(tmp_path, spec, "run", "-w", "1") == 0
    assert play(tmp_path, spec, "straight", "-w", "1") == 0
    assert (tmp_path / "run" / "episodes.jsonl").read_bytes() == (tmp_path / "straight" / "episodes.jsonl").read_bytes()


def test_schema_lists_every_record_field_with_its_value_unit_and_meaning(capsys):
    assert vfm.main(["schema"]) == 0
    rows = [line.split(" | ") for line in capsys.readouterr().out.splitlines()[2:]]
    assert [r[0].strip("| `") for r in rows] == list(vfm.RECORD_FIELDS)
    assert all(len(r) == 5 and r[3].strip() and len(r[4].strip(" |")) > 10 for r in rows)


def test_an_agent_may_return_any_integer_scalar_import_its_neighbours_and_be_a_module_beside_you(tmp_path, capsys):
    """What an agent written elsewhere tends to do: return a torch or numpy integer, import a helper next to its file,
    be named as a module of the folder the user stands in; a bool is no action."""
    (tmp_path / "helper.py").write_text("def first(mask):\n    return mask.nonzero()[0][0]\n")
    (tmp_path / "scalars.py").write_text(textwrap.dedent('''
        import torch
        from helper import first


        class Tensor:
            def act(self, observation, action_mask):
                return torch.tensor(first(action_mask))


        class Bool:
            def act(self, observation, action_mask):
                return True


        def tensor(cfg, device):
            return Tensor()


        def boolean(cfg, device):
            return Bool()
        '''))
    assert play(tmp_path, f"{tmp_path / 'scalars.py'}:tensor", "tensor", "-w", "1") == 0
    with contextlib.chdir(tmp_path):
        assert play(tmp_path, "scalars:tensor", "module", "-w", "1") == 0
    played = [(tmp_path / run / "episodes.jsonl").read_bytes() for run in ("tensor", "module")]
    assert played[0] == played[1]
    capsys.readouterr()
    assert play(tmp_path, f"{tmp_path / 'scalars.py'}:boolean", "bool", "-w", "1") == 2
    assert "action True is not a valid action" in capsys.readouterr().err
