"""The repository is self-contained: no file points outside it, and method citations resolve.

Every tracked file outside ``tests/`` must not mention a path outside the repository (the
``../shared`` folder or its ``shared/spec`` documents), and every ``METHOD.md §N`` or
``docs/method.md §N`` citation in the package must name a section that exists as a numbered
heading of ``docs/method.md`` (and every ``docs/develop.md rule N`` a rule of its "Rules").
"""

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
# "§6.5", and each further section of "§4–§5" or "§5, §6.1".
_CITATION = re.compile(
    r"(?:METHOD(?:\.md)?|docs/method\.md) ?§ ?(\d+(?:\.\d+)*)"
    r"((?:(?:, ?|–| and )§ ?\d+(?:\.\d+)*)*)"
)
_MORE = re.compile(r"§ ?(\d+(?:\.\d+)*)")
_HEADING = re.compile(r"^#{2,4} (\d+(?:\.\d+)*)\.? ", re.M)
_RULE_CITATION = re.compile(r"docs/develop\.md rule (\d+)")
_OUTSIDE = ("../shared", "shared/spec")


def _tracked_files() -> list[str]:
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, text=True
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return [name for name in out.split("\0") if name]


def _text(name: str) -> str | None:
    path = ROOT / name
    if not path.is_file():  # deleted in the working tree, not yet committed
        return None
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        return None  # binary files cite nothing


def method_sections(text: str) -> set[str]:
    """Section numbers that are headings of docs/method.md (``## 6.`` and ``### 6.1``)."""
    return set(_HEADING.findall(text))


def develop_rules(text: str) -> set[str]:
    """Rule numbers of the "## Rules" section of docs/develop.md (``N. **...``)."""
    body = text.split("\n## Rules\n", 1)[1].split("\n## ", 1)[0]
    return set(re.findall(r"^(\d+)\. \*\*", body, re.M))


def cited_sections(text: str) -> list[str]:
    """Every section number a text cites as METHOD.md §N or docs/method.md §N."""
    out = []
    for match in _CITATION.finditer(text):
        out.append(match.group(1).rstrip("."))
        out += [m.rstrip(".") for m in _MORE.findall(match.group(2))]
    return out


def test_no_file_outside_tests_refers_outside_the_repository():
    offenders = []
    for name in _tracked_files():
        if name.startswith("tests/"):
            continue
        text = _text(name)
        if text is None:
            continue
        for lineno, line in enumerate(text.splitlines(), 1):
            if any(s in line for s in _OUTSIDE):
                offenders.append(f"{name}:{lineno}: {line.strip()}")
    assert not offenders, "references outside the repository:\n" + "\n".join(offenders)


def test_every_method_citation_names_a_section_of_docs_method():
    sections = method_sections((ROOT / "docs" / "method.md").read_text(encoding="utf-8"))
    assert {"1", "2", "3", "4", "5", "6", "6.1", "6.5", "7", "8"} <= sections
    missing = []
    for name in _tracked_files():
        if not name.startswith("ncsverify/"):
            continue
        text = _text(name)
        if text is None:
            continue
        for lineno, line in enumerate(text.splitlines(), 1):
            missing += [f"{name}:{lineno}: §{n}" for n in cited_sections(line) if n not in sections]
    assert not missing, "citations of sections docs/method.md does not have:\n" + "\n".join(
        missing
    )


def test_every_rule_citation_names_a_rule_of_docs_develop():
    rules = develop_rules((ROOT / "docs" / "develop.md").read_text(encoding="utf-8"))
    assert {str(n) for n in range(1, 13)} <= rules
    missing = []
    for name in _tracked_files():
        text = _text(name)
        if text is None:
            continue
        missing += [f"{name}: rule {n}" for n in _RULE_CITATION.findall(text) if n not in rules]
    assert not missing, "citations of rules docs/develop.md does not have:\n" + "\n".join(missing)


def test_citation_parsing():
    # The checks above are only as good as these two parsers.
    assert cited_sections("(METHOD.md §6.5) and (docs/method.md §4–§5, METHOD §2.)") == [
        "6.5", "4", "5", "2",
    ]  # fmt: skip
    assert cited_sections("docs/method.md §5, §6.1; see §9 elsewhere") == ["5", "6.1"]
    assert method_sections("# Title\n## 1. A\n### 6.1 B\n#### 8.2 C\ntext ## 7. no\n") == {
        "1", "6.1", "8.2",
    }  # fmt: skip
    doc = "# T\n## Rules\n\n1. **A.** x\n   2. no\n12. **B.**\n## Next\n3. **C.**\n"
    assert develop_rules(doc) == {"1", "12"}
