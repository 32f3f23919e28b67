"""The README is for users: short, its headline generated from the results files, its code runnable."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def test_readme_is_short_and_the_verdict_is_on_its_first_screen():
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 200, len(lines)
    first = "\n".join(lines[:60])
    assert "<!-- headline:start -->" in first and "<!-- headline:end -->" in first
    assert "**Verdict:" in first
    table = first.split("<!-- headline:start -->")[1]
    for row in ("expert", "zero", "stop", "sw", "**semi**"):
        assert f"| {row} |" in table, row


def test_headline_table_matches_the_results_files():
    r = subprocess.run([sys.executable, "benchmarks/headline.py", "--check"], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr


def test_headline_check_fails_when_a_number_is_edited(tmp_path, monkeypatch):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import headline
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    text = README.read_text(encoding="utf-8")
    table = headline.headline()
    assert headline.render(text, table) == text
    edited = text.replace("| **semi** | ", "| **semi** | 9", 1)
    assert edited != text and headline.render(edited, table) == text


def test_readme_python_blocks_run():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(encoding="utf-8"), flags=re.S)
    assert len(blocks) >= 2
    # one interpreter, each block in a fresh namespace (the imports cost more than the blocks)
    runner = "import sys\nfor i, code in enumerate(sys.argv[1:]):\n    exec(compile(code, f'block {i}', 'exec'), {})"
    r = subprocess.run([sys.executable, "-c", runner, *blocks], cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]


def test_the_readme_test_command_is_what_ci_runs():
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    cmd = re.search(r'pip install -e "\.\[test,ray\]" && ruff check \. && python -m pytest', README.read_text())
    assert cmd and cmd.group(0) in ci
