"""The file's layout: the paper's system first; after one divider, the machinery that runs it at scale.
Nothing above the divider names anything defined below it, so a reader of the paper can stop there."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DIVIDER = "# THE MACHINERY"


def defined_names(node: ast.stmt) -> set[str]:
    """The module-level names a top-level statement binds."""
    if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
        return {node.name}
    if isinstance(node, (ast.Assign, ast.AnnAssign)):
        targets = node.targets if isinstance(node, ast.Assign) else [node.target]
        return {n.id for t in targets for n in ast.walk(t) if isinstance(n, ast.Name)}
    return set()


def names_crossing_the_divider(source: str) -> dict[str, set[str]]:
    """For each top-level statement above the divider, the names defined below it that it uses
    (in its body, defaults, decorators and annotations alike)."""
    line = next(i for i, text in enumerate(source.splitlines(), 1) if text.startswith(DIVIDER))
    tree = ast.parse(source)
    above = [n for n in tree.body if n.end_lineno < line]
    below = {name for n in tree.body if n.lineno > line for name in defined_names(n)}
    crossing = {}
    for node in above:
        used = {n.id for n in ast.walk(node) if isinstance(n, ast.Name)} & below
        if used:
            crossing[", ".join(sorted(defined_names(node))) or f"line {node.lineno}"] = used
    return crossing


def test_nothing_above_the_divider_names_anything_below_it():
    assert names_crossing_the_divider((ROOT / "vfm.py").read_text()) == {}


def test_the_check_sees_a_function_that_calls_the_machinery():
    source = ("def paper():\n    return bench() + 1\n\n\ndef clean():\n    return 2\n\n\n"
              f"{DIVIDER}\n\n\ndef bench():\n    return clean()\n")
    assert names_crossing_the_divider(source) == {"paper": {"bench"}}


def test_the_machinery_holds_reproduce_the_gate_shifts_scale_and_bench_and_the_paper_the_rest():
    source = (ROOT / "vfm.py").read_text()
    line = next(i for i, text in enumerate(source.splitlines(), 1) if text.startswith(DIVIDER))
    where = {name: n.lineno > line for n in ast.parse(source).body for name in defined_names(n)}
    for name in ("reproduce_cmd", "run_stages", "ChildProcesses", "RayTasks", "gate_verdicts", "shifts_cmd",
                 "scale_cmd", "bench_cmd", "Reproduction", "cpu_facts"):
        assert where[name], f"{name} is machinery"
    for name in ("Config", "World", "Maps", "VfmEnv", "QNet", "Trainer", "evaluate", "write_tables",
                 "render_episode", "train_cmd", "eval_cmd", "render_cmd", "tables_cmd", "curves_cmd", "main"):
        assert not where[name], f"{name} is the paper's system or a core command"
