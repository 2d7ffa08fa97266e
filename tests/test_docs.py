"""The documentation's commands, links and size: README.md and docs/*.md say only what runs.

Nothing here trains or solves anything; every check parses (~10 s, most of it importing the modules
whose parsers the lazy commands build).

What is checked:

- **Fenced blocks.** Every fenced block (```bash, ```sh, ```shell, ```console or one without a
  language) of README.md and docs/*.md is read line by line: ``\\`` continuations are joined, a
  ``$ `` prompt is dropped and ``# ...`` comments are stripped (shell rules: ``shlex`` with
  ``comments=True``, so a ``#`` inside quotes stays). Lines that start with none of the commands
  below (file listings, sample output, ``rerun FILE``) are not checked.
- ``mbb-suite ...`` lines are parsed, not run, by the suite's own parser
  (``mbb_suite.cli.build_parser(load={command})`` with the lazy command built for real, then
  ``parse_args``): an unknown command or option, a missing required argument or a bad choice fails.
- **Usage synopses** (a line with a token that *starts* with ``[``, e.g. ``[--timesteps N]``; a
  ``[`` inside a token such as ``--set action.low=[5,5]`` is a TOML value, not a synopsis) are
  normalised rather than skipped: the line without its ``[...]`` groups must parse, and each group
  must parse when added to it, once per ``a|b`` alternative of its value; ``...`` and ``…`` (repeat
  marks) are dropped. A group whose value is a placeholder (an upper-case word such as ``N``, or
  ``<name>``) only checks that its option exists and takes a value.
- ``make X [Y] [VAR=value ...]`` lines: every target must be a target of the Makefile and every
  ``VAR`` a variable the Makefile uses; then ``make -n`` with those arguments must succeed, and each
  ``mbb-suite`` command line it would run is parsed as above (so ``make fig4 PROTOCOL=fair V0=1``
  checks the ``figure`` command it expands to).
- ``python -m mbb_suite...`` (in fenced blocks and in inline code): the module exists
  (``importlib.util.find_spec``).
- ```python blocks must be valid Python syntax, and their ``import mbb_suite...`` /
  ``from mbb_suite... import name`` statements must name existing modules and names.
- **Links.** Every relative link and image (``[text](path)``, ``![alt](path)``, outside code) of
  README.md and docs/*.md points to an existing file, relative to the file that holds it; a
  ``#anchor`` into a Markdown file must name one of its headings (GitHub's heading slugs).
- README.md has at most 250 lines.
"""

from __future__ import annotations

import ast
import contextlib
import functools
import importlib
import importlib.util
import io
import os
import re
import shlex
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SHELL_LANGS = {"", "bash", "sh", "shell", "console", "zsh"}
README_MAX_LINES = 250

FENCE = re.compile(r"^(```+|~~~+)[ \t]*([\w+-]*)[^\n]*\n(.*?)^\1[ \t]*$", re.S | re.M)
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
PLACEHOLDER = re.compile(r"^(?:[A-Z][A-Z0-9_]*|<[^>]+>)$")


# ------------------------------------------------------------------ reading the Markdown files


def fenced_blocks(text: str) -> list[tuple[str, str, int]]:
    """(language, body, first line number of the body) of every fenced block."""
    return [(m.group(2).lower(), m.group(3), text.count("\n", 0, m.start(3)) + 1) for m in FENCE.finditer(text)]


def shell_lines(body: str, first_line: int = 1) -> list[tuple[int, str]]:
    """(line number, command line) of a shell block: continuations joined, prompts dropped."""
    out, pending, start = [], "", None
    for number, raw in enumerate(body.split("\n"), first_line):
        line = raw.rstrip()
        if start is None:
            start = number
            if line.lstrip().startswith("$ "):
                line = line.lstrip()[2:]
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        command = (pending + line).strip()
        if command:
            out.append((start, command))
        pending, start = "", None
    if pending.strip():
        out.append((start, pending.strip()))
    return out


def words(command: str) -> list[str]:
    """The shell words of a command line, ``# ...`` comments stripped."""
    return shlex.split(command, comments=True)


def commands_in_docs() -> list[tuple[str, str]]:
    """(where, command line) of every shell line of every fenced block, for the parametrised tests."""
    found = []
    for path in DOCS:
        text = path.read_text()
        for lang, body, first in fenced_blocks(text):
            if lang in SHELL_LANGS:
                found += [(f"{path.relative_to(ROOT)}:{n}", line) for n, line in shell_lines(body, first)]
    return found


def strip_code(text: str) -> str:
    """The text without fenced blocks and inline code spans (links inside code are not links)."""
    text = FENCE.sub(lambda m: "\n" * m.group(0).count("\n"), text)
    return re.sub(r"(`+)(?:(?!\1).)+?\1", "", text)


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    heading = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip())   # a link keeps its text
    return re.sub(r"[^\w\- ]", "", heading.lower()).replace(" ", "-")


@functools.lru_cache(maxsize=None)
def anchors(path: Path) -> frozenset[str]:
    text = FENCE.sub("", path.read_text())
    seen: dict[str, int] = {}
    out = set()
    for m in re.finditer(r"^#{1,6}[ \t]+(.+?)[ \t#]*$", text, re.M):
        base = slug(m.group(1))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return frozenset(out)


# ------------------------------------------------------------------ the command checks


@functools.lru_cache(maxsize=None)
def _parser(command: str):
    from mbb_suite import cli

    return cli.build_parser(load={command} & set(cli.LAZY_COMMANDS))


def _parse(argv: list[str]) -> str | None:
    """None if ``mbb-suite argv`` parses, else argparse's message."""
    command = next((a for a in argv if not a.startswith("-")), "")
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            args = _parser(command).parse_args(argv)
    except SystemExit as exc:
        if exc.code == 0:   # --help
            return None
        return err.getvalue().strip().splitlines()[-1] if err.getvalue().strip() else f"exit {exc.code}"
    if getattr(args, "placeholder", False):
        return f"command {command!r} parsed by its placeholder, not its real parser"
    known = set(_parser(command)._option_string_actions) | _options_below(_subparser(command))
    for word in argv:   # argparse accepts "--time" for "--timesteps": the docs spell options out
        if word.startswith("--") and len(word) > 2 and word.split("=", 1)[0] not in known:
            return f"option {word.split('=', 1)[0]!r} is not spelled out as {command} defines it"
    return None


def _options_below(parser) -> set:
    """The option strings of ``parser`` and of its own sub-commands (``mbb-suite archive add ...``)."""
    import argparse

    known = set(parser._option_string_actions)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                known |= _options_below(sub)
    return known


def _subparser(command: str):
    import argparse

    parser = _parser(command)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[command]


def _split_synopsis(argv: list[str]) -> tuple[list[str], list[list[str]]]:
    """The words outside ``[...]`` groups, and each group's words (repeat marks dropped)."""
    required, groups, current = [], [], None
    for word in argv:
        if word in ("...", "…"):
            continue
        if current is None and word.startswith("["):
            current, word = [], word[1:]
        if current is None:
            required.append(word)
            continue
        closes = word.endswith("]") and word.count("]") > word.count("[")   # "action.low=[5,5]]" closes once
        if closes:
            word = word[:-1]
        word = word.removesuffix("...").removesuffix("…")
        if word:
            current.append(word)
        if closes:
            groups.append(current)
            current = None
    if current is not None:
        raise ValueError(f"unclosed '[' in {' '.join(argv)!r}")
    return required, groups


def check_mbb_suite(argv: list[str]) -> list[str]:
    """The problems of one ``mbb-suite`` command line (its words after ``mbb-suite``)."""
    if not any(w.startswith("[") for w in argv):
        problem = _parse(argv)
        return [problem] if problem else []
    try:
        required, groups = _split_synopsis(argv)
    except ValueError as exc:
        return [str(exc)]
    problems = []
    if (problem := _parse(required)) is not None:
        return [f"without its [...] groups: {problem}"]
    command = next(a for a in required if not a.startswith("-"))
    for group in groups:
        if not group[0].startswith("-"):   # a positional: "[FILE]"
            if all(PLACEHOLDER.match(v) for v in group):
                continue
            option, values = None, group
        else:
            option, values = group[0], group[1:]
        if option and values and all(PLACEHOLDER.match(v) for v in values):
            action = _subparser(command)._option_string_actions.get(option)
            if action is None:
                problems.append(f"[{' '.join(group)}]: {command} has no option {option}")
            elif action.nargs == 0:
                problems.append(f"[{' '.join(group)}]: {option} takes no value")
            continue
        alternatives = [[]]
        for word in values:
            alternatives = [alt + [choice] for alt in alternatives for choice in word.split("|")]
        for alt in alternatives:
            added = [option, *alt] if option else alt
            if (problem := _parse(required + added)) is not None:
                problems.append(f"[{' '.join(added)}]: {problem}")
    return problems


@functools.lru_cache(maxsize=None)
def makefile() -> tuple[frozenset[str], frozenset[str]]:
    """The Makefile's targets and the variables it uses or sets."""
    text = (ROOT / "Makefile").read_text().replace("\\\n", " ")
    targets, variables = set(), set()
    for line in text.splitlines():
        if line.startswith(("\t", "#")) or not line.strip():
            continue
        if m := re.match(r"^([A-Za-z_][\w]*)\s*(?:\?|:|\+)?=", line):
            variables.add(m.group(1))
        elif m := re.match(r"^([^:=#]+?)\s*::?(?!=)", line):
            for name in m.group(1).split():
                if name.startswith(".PHONY"):
                    continue
                targets.add(name)
        if m := re.match(r"^\.PHONY\s*:(.*)$", line):
            targets.update(m.group(1).split())
    variables.update(re.findall(r"\$[({]([A-Za-z_]\w*)[)}]", text))
    return frozenset(t for t in targets if "$" not in t and "%" not in t), frozenset(variables)


def check_make(argv: list[str]) -> list[str]:
    """The problems of one ``make ...`` line (its words after ``make``)."""
    targets, variables = makefile()
    problems = []
    for word in argv:
        if word.startswith("-"):
            problems.append(f"make option {word!r} in the docs (not checked): write targets and VAR=value only")
        elif "=" in word:
            name = word.split("=", 1)[0]
            if name not in variables:
                problems.append(f"{name}= is not a variable of the Makefile")
        elif word not in targets:
            problems.append(f"{word!r} is not a target of the Makefile")
    if problems:
        return problems
    env = {k: v for k, v in os.environ.items() if k not in variables and not k.startswith("MAKE")}
    run = subprocess.run(["make", "-n", "-C", str(ROOT), *argv], capture_output=True, text=True, env=env, timeout=60)
    if run.returncode != 0:
        return [f"make -n failed: {run.stderr.strip()}"]
    for line in run.stdout.replace("\\\n", " ").splitlines():
        parts = words(line) if "mbb-suite" in line else []
        for i, word in enumerate(parts):
            if word.endswith("/mbb-suite") or word == "mbb-suite":
                problems += [f"recipe {' '.join(parts[i:])!r}: {p}" for p in check_mbb_suite(parts[i + 1:])]
            elif word == "-m" and i + 1 < len(parts) and parts[i + 1].startswith("mbb_suite"):
                problems += check_module(parts[i + 1])
    return problems


def check_module(name: str) -> list[str]:
    try:
        found = importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        found = False
    return [] if found else [f"python -m {name}: no such module"]


def check_shell_line(line: str) -> list[str]:
    """The problems of one shell line of the docs; [] for lines that are not suite commands."""
    first = line.split()[0] if line.split() else ""
    if first not in ("mbb-suite", "make", "python", "python3") and not first.endswith("/python"):
        return []   # a file listing, sample output, another tool
    try:
        parts = words(line)
    except ValueError as exc:
        return [f"not a shell line: {exc}"]
    if not parts:
        return []
    if parts[0] == "mbb-suite":
        return check_mbb_suite(parts[1:])
    if parts[0] == "make":
        return check_make(parts[1:])
    if parts[0] in ("python", "python3") or parts[0].endswith("/python"):
        if len(parts) > 2 and parts[1] == "-m" and parts[2].startswith("mbb_suite"):
            return check_module(parts[2])
    return []


def check_python_block(body: str) -> list[str]:
    try:
        tree = ast.parse(body)
    except SyntaxError as exc:
        return [f"not valid Python: {exc}"]
    problems = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            problems += [p for a in node.names if a.name.startswith("mbb_suite") for p in check_module(a.name)]
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("mbb_suite"):
            if problems_module := check_module(node.module):
                problems += problems_module
                continue
            for alias in node.names:
                if importlib.util.find_spec(f"{node.module}.{alias.name}") is None and \
                        not hasattr(importlib.import_module(node.module), alias.name):
                    problems.append(f"from {node.module} import {alias.name}: no such name")
    return problems


# ------------------------------------------------------------------ the tests


COMMANDS = commands_in_docs()


@pytest.mark.parametrize("where,line", COMMANDS, ids=[w for w, _ in COMMANDS])
def test_every_documented_command_parses(where, line):
    problems = check_shell_line(line)
    assert not problems, f"{where}: {line}\n  " + "\n  ".join(problems)


def test_the_docs_document_commands():
    """The extraction finds the commands (an empty list would pass every parametrised test)."""
    suite = [line for _, line in COMMANDS if line.startswith("mbb-suite ")]
    make = [line for _, line in COMMANDS if line.startswith("make ")]
    assert len(suite) >= 20 and len(make) >= 10, (len(suite), len(make))
    assert any(w.startswith("README.md") for w, _ in COMMANDS)


def test_python_blocks_are_valid():
    problems = []
    for path in DOCS:
        for lang, body, first in fenced_blocks(path.read_text()):
            if lang in ("python", "py", "pycon"):
                problems += [f"{path.relative_to(ROOT)}:{first}: {p}" for p in check_python_block(body)]
    assert problems == []


def test_python_m_modules_in_inline_code_exist():
    problems = []
    for path in DOCS:
        for name in re.findall(r"python3? -m (mbb_suite[\w.]*)", path.read_text()):
            problems += [f"{path.relative_to(ROOT)}: {p}" for p in check_module(name)]
    assert problems == []


def test_relative_links_point_to_existing_files_and_headings():
    problems = []
    for path in DOCS:
        text = strip_code(path.read_text())
        for m in LINK.finditer(text):
            target = m.group(1)
            if re.match(r"^[a-z][a-z0-9+.-]*:", target):   # http:, https:, mailto:
                continue
            file_part, _, anchor = target.partition("#")
            dest = (path.parent / file_part).resolve() if file_part else path
            where = f"{path.relative_to(ROOT)}:{text.count(chr(10), 0, m.start()) + 1}"
            if not dest.exists():
                problems.append(f"{where}: {target} -> no such file")
            elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
                problems.append(f"{where}: {target} -> no heading #{anchor} in {dest.name}")
    assert problems == []


def test_readme_is_short():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines (at most {README_MAX_LINES})"


def test_the_checks_catch_broken_commands():
    """The checker is not vacuous: each kind of mistake is reported."""
    assert check_shell_line("mbb-suite train --task car --variant vi-fixed") == []
    assert check_shell_line("mbb-suite train --tsk car")                         # unknown option
    assert check_shell_line("mbb-suite train --task car --time 100")             # abbreviated option
    assert check_shell_line("mbb-suite trian --task car")                        # unknown command
    assert check_shell_line("mbb-suite archive materialise x")                   # missing --out (a required option)
    assert check_shell_line("mbb-suite figure fig9")                             # bad choice
    assert check_shell_line("mbb-suite sweep x.toml [--backend local|rey]")      # bad alternative
    assert check_shell_line("mbb-suite train --task car [--timestep N]")        # unknown synopsis option
    assert check_shell_line("mbb-suite train --task car [--timesteps N] [--protocol fair|paper]") == []
    assert check_shell_line("make fig8")                                         # no such target
    assert check_shell_line("make fig2 TIMESTEP=10")                             # no such variable
    assert check_shell_line("make fig2 QUICK=1 PROTOCOL=fair") == []
    assert check_shell_line("python -m mbb_suite.benchmark")                     # no such module
    assert check_shell_line("rerun runs/car.rrd  # not a suite command") == []
    assert check_python_block("from mbb_suite import no_such_thing")
    assert check_python_block("x = (")
    [(number, line)] = shell_lines("mbb-suite train --task car \\\n    --lam 0.95  # a comment\n")
    assert number == 1 and words(line) == ["mbb-suite", "train", "--task", "car", "--lam", "0.95"]
