"""The repository cites only what is in it: code, data files and docs point at files a user has.

The developers' own notes (the design decisions, the paper specification, the audit of the reference
code) live outside the repository, so a citation of them is a dead end for a user. What the user has
instead: ``docs/design.md`` with its decisions D1 … D13 (a bare "D6" in a comment means its section
D6), ``docs/fidelity.md``, ``docs/methods.md``, ``docs/results.md`` and the rest of ``docs/``.

Every text file (no NUL byte in its first 8 KB, valid UTF-8) under ``mbb_suite/``, ``baselines/``,
``tasks/``, ``docs/`` and README.md, Makefile, pyproject.toml is checked for:

(a) the names of the developers' notes: ``DECISIONS``, ``paper_spec``, ``reference_audit``,
    ``../shared`` and section-sign citations (``§7.4``), which only those notes had;
(b) paths ``docs/...``, ``baselines/...`` and ``tasks/...`` that do not exist. Patterns and
    placeholders (a path with ``<``, ``*``, ``{`` or ``$``, ``…``), words without an extension
    (``baselines/name``) and the example names in ``EXAMPLES`` are not paths; a ``#anchor`` is
    dropped (``tests/test_docs.py`` checks anchors);
(c) ``design.md D<n>`` citations (also ``design.md D1-D5``, ``[design.md, D9](...)``) whose section
    ``D<n>`` design.md lacks, and bare ``D<n>`` in the package's code and the task files, which mean
    the same sections (``baselines/ablations.toml`` and the docs also use D0, D1, … as names of
    ablation items, so a bare ``D<n>`` is checked only in ``mbb_suite/`` and ``tasks/``).
"""

from __future__ import annotations

import functools
import re
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCOPE = ["mbb_suite", "baselines", "tasks", "docs", "README.md", "Makefile", "pyproject.toml"]

# Files other engineers are rewriting now, with the one citation each still holds. Remove an entry
# as soon as its file is fixed (the test warns when an entry is no longer needed).
PENDING: dict[str, set[str]] = {}   # files allowed to cite one of them for now (none)

# Names of a user's own files in the docs' examples, not files of the repository.
EXAMPLES = {"tasks/my.toml"}

PRIVATE = re.compile(r"DECISIONS|paper_spec|reference_audit|\.\./shared|§\s*\d")
PATH = re.compile(r"(?<![\w./-])((?:docs|baselines|tasks)/[^\s`'\"()\[\],;:|]*)")
DESIGN_CITE = re.compile(r"design\.md`?\]?,?\s*(?:section\s+)?D(\d+)(?:\s*[-–]\s*D(\d+))?")
BARE_D = re.compile(r"\bD(\d+)\b")


@functools.cache
def text_files() -> tuple[tuple[str, str], ...]:
    out = []
    for name in SCOPE:
        base = ROOT / name
        for path in [base] if base.is_file() else sorted(base.rglob("*")):
            if not path.is_file() or "__pycache__" in path.parts:
                continue
            with open(path, "rb") as fh:
                if b"\0" in fh.read(8192):
                    continue
            try:
                text = path.read_text(encoding="utf-8")
            except UnicodeDecodeError:
                continue
            out.append((path.relative_to(ROOT).as_posix(), text))
    return tuple(out)


def design_sections(text: str | None = None) -> set[int]:
    """The numbers n of design.md's ``## D<n>. ...`` sections."""
    text = (ROOT / "docs" / "design.md").read_text() if text is None else text
    return {int(n) for n in re.findall(r"^##\s+D(\d+)\.", text, re.M)}


def _line(text: str, pos: int) -> int:
    return text.count("\n", 0, pos) + 1


def private_citations(rel: str, text: str) -> list[str]:
    allowed = PENDING.get(rel, set())
    return [f"{rel}:{_line(text, m.start())}: cites {m.group(0)!r}, a file outside the repository"
            for m in PRIVATE.finditer(text) if m.group(0) not in allowed]


def missing_paths(rel: str, text: str) -> list[str]:
    problems = []
    for m in PATH.finditer(text):
        token = m.group(1).partition("#")[0].rstrip(".")
        if any(c in token for c in "<*{$…") or token in EXAMPLES:
            continue
        if "." not in token.rsplit("/", 1)[-1] and not token.endswith("/"):
            continue   # a word ("baselines/name"), not a file name
        if not (ROOT / token).exists():
            problems.append(f"{rel}:{_line(text, m.start())}: {token} does not exist")
    return problems


def missing_sections(rel: str, text: str, sections: set[int]) -> list[str]:
    problems = []
    for m in DESIGN_CITE.finditer(text):
        for n in filter(None, m.groups()):
            if int(n) not in sections:
                problems.append(f"{rel}:{_line(text, m.start())}: {m.group(0)!r}, design.md has no D{n}")
    if rel.startswith(("mbb_suite/", "tasks/")):
        for m in BARE_D.finditer(text):
            if int(m.group(1)) not in sections:
                problems.append(f"{rel}:{_line(text, m.start())}: {m.group(0)} is no section of docs/design.md")
    return problems


def test_no_citations_of_files_outside_the_repository():
    problems = [p for rel, text in text_files() for p in private_citations(rel, text)]
    assert not problems, "\n".join(problems)
    for rel, names in PENDING.items():
        text = dict(text_files()).get(rel, "")
        for name in names:
            if name not in text:
                warnings.warn(f"PENDING in tests/test_references.py: {rel} no longer cites {name!r}; "
                              "remove the entry")


def test_cited_paths_exist():
    problems = [p for rel, text in text_files() for p in missing_paths(rel, text)]
    assert not problems, "\n".join(problems)


def test_design_decisions_cited_exist():
    sections = design_sections()
    assert sections >= set(range(1, 14)), f"docs/design.md lacks decisions: {set(range(1, 14)) - sections}"
    problems = [p for rel, text in text_files() for p in missing_sections(rel, text, sections)]
    assert not problems, "\n".join(problems)


def test_the_checks_catch_broken_references():
    sections = {1, 2, 6}
    assert private_citations("mbb_suite/x.py", "the discount (DECISIONS D6)")
    assert private_citations("mbb_suite/x.py", "per tensor (paper_spec §7.4)")
    assert private_citations("mbb_suite/x.py", "see ../shared/design/x.md")
    assert private_citations("docs/x.md", "as equalised (§11.7)")
    assert not private_citations("mbb_suite/x.py", "the discount (docs/design.md D6)")
    assert missing_paths("docs/x.md", "see `docs/nonexistent.md` and docs/img/none.png")[1:]
    assert missing_paths("docs/x.md", "the grid baselines/no_such_grid.npz")
    assert missing_paths("README.md", "[x](docs/no_such_page.md#anchor)")
    assert not missing_paths("docs/x.md", "docs/design.md, baselines/ppo.yml, tasks/car.toml, baselines/reference/")
    assert not missing_paths("docs/x.md", "baselines/vm_<source>_<task>.pt, tasks/*.toml, baselines/…, "
                                          "f'baselines/{name}', baselines/name, tasks/my.toml")
    assert missing_sections("mbb_suite/x.py", "(docs/design.md D7)", sections)
    assert missing_sections("docs/x.md", "[design.md, D9](design.md#d9-x)", sections)
    assert missing_sections("mbb_suite/x.py", "(docs/design.md D1-D5)", sections)
    assert missing_sections("tasks/x.toml", "dt = 0.05   # (D4)", sections)
    assert not missing_sections("mbb_suite/x.py", "(docs/design.md D1-D2), D6, 3D, (..., D)", sections)
    assert not missing_sections("baselines/ablations.toml", 'name = "D3"', sections)
    assert design_sections("## D1. a\n## D12. b\n## Nothing lost\n") == {1, 12}
