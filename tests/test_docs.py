"""The README and docs/*.md are true to the code: every repository path they cite exists (and a
cited test function too), every `fapclone` command and subcommand exists, and every option cited
with it is one the command accepts (the argparse tree of tracker.cli.build_parser)."""
from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from tracker.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))
#: First components of the paths a document may cite in the repository.
TOP = ("render/", "tracker/", "tests/", "docs/", "notebooks/", ".ci/", "setup.sh", "pyproject.toml",
       "README.md", "package.json")


def _code_spans(text: str) -> list[str]:
    """Inline code spans and the lines of fenced code blocks."""
    out = []
    for block in re.findall(r"```[^\n]*\n(.*?)```", text, re.S):
        out += _joined(block.splitlines())
    text = re.sub(r"```.*?```", "", text, flags=re.S)
    out += re.findall(r"`([^`\n]+)`", text)
    return out


def _joined(lines: list[str]) -> list[str]:
    """Shell lines with their backslash continuations joined."""
    out, cur = [], ""
    for ln in lines:
        if ln.rstrip().endswith("\\"):
            cur += ln.rstrip()[:-1] + " "
            continue
        out.append(cur + ln)
        cur = ""
    return out + ([cur] if cur else [])


def _links(text: str) -> list[str]:
    return re.findall(r"\]\(([^)\s#]+)(?:#[^)]*)?\)", text)


def cited_paths(doc: Path) -> list[str]:
    text = doc.read_text()
    found = []
    for span in _code_spans(text) + _links(text):
        for tok in re.split(r"[\s,;()\[\]]+", span):
            tok = tok.strip("'\".:")
            if doc.parent != ROOT and not tok.startswith(TOP) and (doc.parent / tok).exists():
                continue                                             # relative to docs/
            if tok.startswith(TOP) and not any(ch in tok for ch in "*?{}<>$…|"):
                found.append(tok)
    return found


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_cited_paths_exist(doc):
    missing = []
    for tok in cited_paths(doc):
        path, _, name = tok.replace("::", ":").partition(":")
        p = ROOT / path.rstrip("/")
        if not p.exists() and not (doc.parent / path).exists():
            missing.append(tok)
        elif name and p.suffix == ".py" and not re.search(
                rf"^\s*(def|class) {re.escape(name.split('[')[0])}\b|^{re.escape(name)}\s*[:=]",
                p.read_text(), re.M):
            missing.append(tok)                                    # path:function, path::test
    assert not missing, f"{doc.name} cites what the repository does not have: {missing}"


# ----------------------------------------------------------------- commands
def _subparsers(p: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            return dict(a.choices)
    return {}


def _options(p: argparse.ArgumentParser) -> set[str]:
    return {s for a in p._actions for s in a.option_strings}


def commands(doc: Path) -> list[str]:
    """Every `fapclone …` command line the document cites (inline, tables, code blocks)."""
    out = []
    for span in _code_spans(doc.read_text()):
        for m in re.finditer(r"(?:^|[\s/(])fapclone((?:\s+[^\s`]+)*)", span):
            out.append("fapclone" + m.group(1))
    return out


def check_command(parser: argparse.ArgumentParser, cmd: str) -> list[str]:
    """What in `cmd` the parser does not know: unknown subcommands (alternatives a|b each) and
    options (those after the last subcommand, checked against it and its parents)."""
    cmd = re.split(r"\s#", cmd)[0]                                  # a shell comment
    words = re.sub(r"[\[\]{}()]", " ", cmd.replace("\\|", "|")).split()[1:]
    level = [parser]
    chain = [parser]
    problems = []
    i = 0
    while i < len(words) and not words[i].startswith("-"):
        subs = {}
        for p in level:
            subs.update(_subparsers(p))
        if not subs:
            break
        alts = [w for w in words[i].split("|") if w]
        known = [a for a in alts if a in subs]
        if not known:
            if all(re.fullmatch(r"[a-z][a-z0-9-]*", a) for a in alts):
                problems += [f"no {'sub' * (i > 0)}command {a!r}" for a in alts]
            break
        problems += [f"no subcommand {a!r}" for a in alts
                     if a not in subs and re.fullmatch(r"[a-z][a-z0-9-]*", a)]
        level = [subs[a] for a in known]
        chain += level
        i += 1
    opts = set().union(*(_options(p) for p in chain))
    for w in words[i:]:
        for o in re.findall(r"(?:^|\|)(--?[a-z][a-z0-9-]*)", w):
            if o not in opts:
                problems.append(f"no option {o}")
        if w in ("|", "&&", ";", ">", "2>&1") or w.startswith(">"):
            break                                                  # a pipe or the next command
    return problems


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_cited_commands_and_options_exist(doc):
    parser = build_parser()
    bad = {}
    for cmd in commands(doc):
        problems = check_command(parser, cmd)
        if problems:
            bad[cmd] = problems
    assert not bad, f"{doc.name}: {bad}"


def test_the_checker_finds_what_is_wrong():
    """The checks can fail: made-up commands, subcommands, options and paths are reported."""
    parser = build_parser()
    assert check_command(parser, "fapclone fap encode in.fap -o out.fba --quant 3") == []
    assert check_command(parser, "fapclone fap info|encode|decode …") == []
    assert check_command(parser, "fapclone track --json") == ["no option --json"]
    assert check_command(parser, "fapclone fap transmogrify x") == ["no subcommand 'transmogrify'"]
    assert check_command(parser, "fapclone warpdrive") == ["no command 'warpdrive'"]
    assert "no subcommand 'sideways'" in check_command(parser, "fapclone fap info|sideways")
    doc = ROOT / "tests" / "data" / "_doc_probe.md"
    try:
        doc.write_text("See `tracker/nowhere.py`, `tests/test_docs.py::test_nothing` and "
                       "`tests/test_docs.py::test_cited_paths_exist`.\n")
        assert cited_paths(doc) == ["tracker/nowhere.py", "tests/test_docs.py::test_nothing",
                                    "tests/test_docs.py::test_cited_paths_exist"]
    finally:
        doc.unlink()


def test_slow_marks_name_tests_that_exist():
    """conftest.py's SLOW_MODULES / SLOW_TESTS name real modules and tests (a renamed test must
    not silently fall into the fast subset)."""
    import conftest
    for module in conftest.SLOW_MODULES:
        assert (ROOT / "tests" / f"{module}.py").is_file(), module
    for entry in conftest.SLOW_TESTS:
        module, _, name = entry.partition("::")
        text = (ROOT / "tests" / f"{module}.py").read_text()
        assert re.search(rf"^def {name}\(", text, re.M), entry
