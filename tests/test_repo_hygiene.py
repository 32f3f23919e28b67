"""The repository speaks of the project, not of its history, and points only at files it has.

Why: a reader cannot act on a label of the work's chronology or on an issue number; they can act
on the measured fact and the file that holds the evidence. So every tracked text file (but the
changelog, which is history by design) is checked for

* history labels: a numbered working session, an issue number (``issue`` + number, or ``#`` +
  number in prose), written as the measured reason instead;
* absolute machine paths (a home, scratch or work folder of one machine): relative paths or
  placeholders work on any clone;
* pointers that lead nowhere: a repo-relative path under ``benchmarks/``, ``docs/``,
  ``recipes/``, ``semi_torchrl/`` or ``tests/`` in a Markdown link or backtick span of a ``.md``
  file, or in a comment or docstring, must exist in the checkout (globs and placeholders, with
  ``<``, ``*``, ``[`` or ``{``, are not checked); relative Markdown links resolve against the file's
  folder.

Each failure lists every offending ``file:line``.
"""

from __future__ import annotations

import ast
import functools
import io
import re
import subprocess
import tokenize
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SELF = Path(__file__).resolve().relative_to(ROOT).as_posix()
HISTORY_EXEMPT = {"CHANGELOG.md"}  # the changelog is the one place for the project's history

HISTORY = re.compile(r"(?i)\bsessions? ?[0-9]|\bissue ?#?[0-9]|(?<![\w&#/])#[0-9]{1,3}\b")
MACHINE_PATH = re.compile(r"(?<![\w.])/(work|tmp|root|home|Users)/")
# a repo-relative path under one of the tracked top folders, up to a space, quote or bracket
REPO_PATH = re.compile(r"(?<![\w./-])(?:benchmarks|docs|recipes|semi_torchrl|tests)/[^\s`'\"()\[\]|,;:]*")
PLACEHOLDER = re.compile(r"[<>*{}…$]|\.\.\.")
MD_LINK = re.compile(r"\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
MD_REF_LINK = re.compile(r"^\s*\[[^\]]+\]:\s*(\S+)", re.M)
BACKTICKS = re.compile(r"(`+)(.+?)\1", re.S)


@functools.lru_cache(maxsize=1)
def _tracked_text() -> dict[str, str]:
    """Tracked path -> text for every tracked file that is UTF-8 text and present on disk."""
    try:
        out = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-z"], capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout (or no git): the tracked files are unknown")
    files: dict[str, str] = {}
    for name in out.decode().split("\0"):
        path = ROOT / name
        if not name or not path.is_file():  # deleted in the working tree
            continue
        data = path.read_bytes()
        if b"\0" in data[:8192]:
            continue
        try:
            files[name] = data.decode("utf-8")
        except UnicodeDecodeError:
            continue
    return files


def _line(text: str, offset: int) -> int:
    return text.count("\n", 0, offset) + 1


def _snippet(text: str, start: int, end: int) -> str:
    a, b = max(text.rfind("\n", 0, start) + 1, start - 40), text.find("\n", end)
    b = len(text) if b < 0 else min(b, end + 40)
    return text[a:b].strip()


def _scan(pattern: re.Pattern, skip: set[str]) -> list[str]:
    found = []
    for name, text in _tracked_text().items():
        if name in skip:
            continue
        for m in pattern.finditer(text):
            found.append(f"{name}:{_line(text, m.start())}: {_snippet(text, m.start(), m.end())}")
    return found


def test_no_history_labels():
    found = _scan(HISTORY, HISTORY_EXEMPT)
    assert not found, ("history labels (a working session's number, an issue number): say why, with the "
                       "measured fact and the evidence file, instead:\n" + "\n".join(found))


def test_no_absolute_machine_paths():
    found = _scan(MACHINE_PATH, {SELF})
    assert not found, ("absolute machine paths: use a path relative to the repository or a placeholder:\n"
                       + "\n".join(found))


# ------------------------------------------------------------------ pointers that must exist


def _python_notes(text: str) -> list[tuple[int, str]]:
    """(first line, text) of every comment and docstring of a Python source."""
    notes: list[tuple[int, str]] = []
    try:
        for tok in tokenize.generate_tokens(io.StringIO(text).readline):
            if tok.type == tokenize.COMMENT:
                notes.append((tok.start[0], tok.string))
        tree = ast.parse(text)
    except (SyntaxError, tokenize.TokenError):
        return notes
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if (isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant)
                    and isinstance(first.value.value, str)):
                notes.append((first.lineno, first.value.value))
    return notes


def _hash_comments(text: str) -> list[tuple[int, str]]:
    """(line, text) of the ``#`` comments of a YAML, TOML or shell file."""
    notes = []
    for i, line in enumerate(text.splitlines(), 1):
        m = re.search(r"(?:^|\s)#", line)
        if m:
            notes.append((i, line[m.start():]))
    return notes


def _repo_paths(text: str) -> list[tuple[int, str]]:
    """(line offset within ``text``, path) of each checkable repo-relative path in ``text``."""
    out = []
    for m in REPO_PATH.finditer(text):
        path = m.group(0)
        if PLACEHOLDER.search(path) or text[m.end():m.end() + 1] == "[":  # a glob's [...] class
            continue
        path = path.split("#", 1)[0].rstrip(".")
        if path:
            out.append((text.count("\n", 0, m.start()), path))
    return out


def _dangling_in_markdown(name: str, text: str) -> list[str]:
    found = []
    folder = (ROOT / name).parent
    for m in [*MD_LINK.finditer(text), *MD_REF_LINK.finditer(text)]:
        target = m.group(1)
        if re.match(r"[A-Za-z][\w+.-]*:|#", target) or PLACEHOLDER.search(target):
            continue  # a URL, a mail address, an anchor in this file, a placeholder
        target = target.split("#", 1)[0]
        base = ROOT if target.startswith("/") else folder
        if target and not (base / target.lstrip("/")).exists():
            found.append(f"{name}:{_line(text, m.start(1))}: link {target}")
    for m in BACKTICKS.finditer(text):
        for dl, path in _repo_paths(m.group(2)):
            if not (ROOT / path).exists():
                found.append(f"{name}:{_line(text, m.start(2)) + dl}: {path}")
    return found


def test_mentioned_paths_exist():
    found = []
    for name, text in _tracked_text().items():
        if name in HISTORY_EXEMPT:  # history may name what has since moved
            continue
        suffix = Path(name).suffix
        if suffix == ".md":
            found += _dangling_in_markdown(name, text)
            continue
        if suffix == ".py":
            notes = _python_notes(text)
        elif suffix in {".yaml", ".yml", ".toml", ".txt", ".sh", ".cfg", ".ini", ""}:
            notes = _hash_comments(text)
        else:
            continue
        for line, note in notes:
            for dl, path in _repo_paths(note):
                if not (ROOT / path).exists():
                    found.append(f"{name}:{line + dl}: {path}")
    assert not found, ("paths that do not exist in the checkout (point at the file that holds the "
                       "evidence, or write a placeholder with <...>):\n" + "\n".join(sorted(set(found))))


SES, ISS, H = "sess" + "ion", "iss" + "ue", "#"  # split, so that this file holds no label itself


@pytest.mark.parametrize("text, hits", [
    (f"as measured in {SES} 12 ({ISS} {H}10)", 2),
    (f"{SES.title()}s 8–9 and {ISS} 12 and ({H}11)", 3),
    (f"the {SES}17_env_overhead folder", 1),
    ("a gamepad session ends; colour #1f77b4; `# 1.` a comment; x[#]", 0),
])
def test_the_history_pattern_finds_labels_and_spares_prose(text, hits):
    assert len(HISTORY.findall(text)) == hits


def test_the_path_checks_skip_placeholders_and_resolve_markdown_links(tmp_path):
    paths = [p for _, p in _repo_paths("see benchmarks/results/<name>.md, docs/DESIGN.md. and tests/x_*.py "
                                       "and tests/x_s[02]_a.py")]
    assert paths == ["docs/DESIGN.md"]
    md = "[a](../README.md) [b](missing.md) [c](https://x.org/docs/y) `docs/nope.md` `docs/`"
    found = _dangling_in_markdown("docs/x.md", md)
    assert [f.split(": ", 1)[1] for f in found] == ["link missing.md", "docs/nope.md"]
