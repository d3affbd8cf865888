"""The docs cite what exists: every link, path and section that README.md and artifacts/README.md name
resolves in the repository (HISTORY.md may name what is gone: it is the history)."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = {"README.md": ROOT / "README.md", "artifacts/README.md": ROOT / "artifacts" / "README.md",
        "HISTORY.md": ROOT / "artifacts" / "HISTORY.md"}
REPO_ROOTS = ("artifacts/", "configs/", "tests/", ".ci/")
PLACEHOLDER = re.compile(r"[A-Z]{2,}|\btK\b|\btS\b|\.\.\.|\*|^runs/|/runs/")  # METHOD-tK, SHIFT/, ...: not a path


def prose(path: Path) -> str:
    """A doc without its code blocks (a call in a code block is not a citation)."""
    return re.sub(r"```.*?```", "", path.read_text(), flags=re.S)


def headings(path: Path) -> list[str]:
    return [line.lstrip("#").strip() for line in path.read_text().splitlines() if re.match(r"#{1,6} ", line)]


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation but hyphens dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.lower()).replace(" ", "-")


def test_every_link_resolves_to_a_file_and_its_anchor_to_a_heading():
    for name in ("README.md", "artifacts/README.md", "HISTORY.md"):
        doc = DOCS[name]
        for target, anchor in re.findall(r"\]\(([^)#\s]*)(?:#([^)\s]+))?\)", doc.read_text()):
            path = (doc.parent / target) if target else doc
            assert path.exists(), f"{name}: {target}"
            if anchor:
                assert anchor in {slug(h) for h in headings(path)}, f"{name}: {target}#{anchor}"


def test_every_path_the_readmes_name_exists():
    for name in ("README.md", "artifacts/README.md"):
        doc = DOCS[name]
        for path in re.findall(r"`([\w.-]+/[\w./-]*)`", doc.read_text()):
            if PLACEHOLDER.search(path) or (name == "README.md" and not path.startswith(REPO_ROOTS)):
                continue  # (README.md's other paths are inside a run folder: tb/, models/)
            here = [ROOT / path, doc.parent / path]  # the repository's, or (artifacts/README.md) the folder's
            assert any(p.exists() for p in here), f"{name} names `{path}`"


def test_every_section_a_doc_or_config_cites_by_name_is_a_heading_of_that_doc():
    cited = re.compile(r"(artifacts/README\.md|HISTORY\.md|README\.md|README)`?\)?,?:? ?\(?\"([^\"]+)\"")
    texts = [*DOCS.values(), *(ROOT / "configs").glob("*.toml"), ROOT / "vfm.py"]
    for path in texts:
        for doc, section in cited.findall(" ".join(path.read_text().split())):
            target = DOCS["HISTORY.md" if doc == "HISTORY.md" else "artifacts/README.md" if "artifacts" in doc
                          else "README.md"]
            if path.name == "README.md" and path.parent.name == "artifacts" and doc == "README.md":
                target = DOCS["artifacts/README.md"] if section in headings(DOCS["artifacts/README.md"]) else target
            assert section in headings(target), f"{path.relative_to(ROOT)} cites {doc} \"{section}\""


def test_every_section_named_in_parentheses_is_a_heading_of_the_docs():
    every = {h for doc in DOCS.values() for h in headings(doc)}
    for name in ("README.md", "artifacts/README.md"):
        for section in (" ".join(s.split()) for s in re.findall(r"\(\"([^\"]+)\"\)", prose(DOCS[name]))):
            assert section in every, f"{name} cites (\"{section}\")"
