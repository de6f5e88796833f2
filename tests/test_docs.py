"""The acceptance rules are numbered once, in `verify.py`'s docstring; the README, the
architecture notes, the code and the tests cite those numbers. A citation of a rule that the
list does not hold (a renumbered or primed rule left behind) fails here, naming the file and
the line."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

pytestmark = pytest.mark.quick

ROOT = Path(__file__).resolve().parents[1]
VERIFY = ROOT / "conceptgraphs_refobj" / "verify.py"
CITE = re.compile(r"\b[Rr]ules? (\d+)('(?!s\b))?(?:\s*(?:-|and)\s*(\d+)('(?!s\b))?)?")


def numbered_rules() -> list[int]:
    import ast

    doc = ast.get_docstring(ast.parse(VERIFY.read_text()))
    return [int(m.group(1)) for m in re.finditer(r"^(\d+)\. ", doc, flags=re.M)]


def citing_files() -> list[Path]:
    files = [ROOT / "README.md", ROOT / "docs" / "ARCHITECTURE.md"]
    for folder in ("conceptgraphs_refobj", "tests", "bench"):
        files += sorted((ROOT / folder).rglob("*.py"))
    return files


def test_the_rules_are_numbered_one_to_n_without_gaps():
    numbers = numbered_rules()
    assert numbers == list(range(1, len(numbers) + 1)), numbers
    assert len(numbers) >= 12


def test_every_citation_names_a_rule_of_the_list():
    last = len(numbered_rules())
    bad = []
    for path in citing_files():
        if path == Path(__file__).resolve():
            continue
        for k, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            for m in CITE.finditer(line):
                cited = [int(m.group(1))] + ([int(m.group(3))] if m.group(3) else [])
                primed = m.group(2) or m.group(4)
                if primed or any(not 1 <= n <= last for n in cited):
                    bad.append(f"{path.relative_to(ROOT)}:{k}: '{m.group(0)}'")
    assert not bad, "citations of rules verify.py does not number:\n" + "\n".join(bad)


def test_the_check_sees_a_stale_citation():
    """The pattern catches what it is for: a primed rule and one past the end of the list; a
    possessive ("rule 10's bar") is no prime."""
    last = len(numbered_rules())
    found = [(m.group(0), bool(m.group(2) or m.group(4)))
             for m in CITE.finditer(f"as rule 8' says, with rule 10's bar, and rules 3-{last + 1}")]
    assert found == [("rule 8'", True), ("rule 10", False), (f"rules 3-{last + 1}", False)]
