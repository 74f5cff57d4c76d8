"""The repository stands alone (issue 15): nothing it tracks points at a file it does not hold.

Every tracked text file (`git ls-files`) is scanned for
- a path into the folder beside the checkout that once held the project's reference notes and
  fixtures, or any absolute path into the machine's /work tree;
- markdown documents that are not in the repository: markdown links `[text](target)` (any
  target that is not a URL), and bare mentions such as `docs/maths.md` or `decisions.md` in
  prose, comments and docstrings. A mention with a folder resolves against the repository root
  or the mentioning file's folder; a bare name must be the name of some tracked file;
- citations of a section or anchor that the cited document lacks: `docs/x.md §N` (a heading
  numbered N) and `docs/x.md#anchor` (GitHub's slug of a heading).
Not counted: URLs, glob patterns (`docs/*.md`), files of other repositories written
`owner/repo:path` (as in docs/vicon.md), and the names in THIRD_PARTY_DOCS.

The third-party fixtures must also still be the bytes their provenance names.
"""

from __future__ import annotations

import hashlib
import re
import subprocess
from pathlib import Path, PurePosixPath

import pytest

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "tests" / "fixtures"

THIRD_PARTY_DOCS: dict[str, str] = {
    "LICENSE.md": "pyomeca's licence file, named where tests/fixtures/PROVENANCE.md says where "
                  "the copy LICENSE.pyomeca-Apache-2.0.txt comes from",
}
"""Bare document names that are another project's files, each with the reason it is named."""

NOT_SCANNED = {
    "tests/fixtures/": "third-party bytes, kept unedited (tests/fixtures/PROVENANCE.md)",
    "agent/log/foxglove_schemas/": "Foxglove's schemas, vendored unmodified (its PROVENANCE.md)",
    "tests/test_standalone.py": "this file: its examples are the bad references it must catch",
}
"""Tracked paths whose text is not scanned, with the reason. The PROVENANCE.md files in them are
ours and are scanned."""

OUTSIDE = re.compile(
    r"(?:\.\.|/work)[/\\]shared\b"                         # the sibling folder, relative or not
    r"|\bshared[/\\](?:fixtures|reference|tools|hooks)\b"  # ... or one of its subfolders
    r"""|/\s*["']shared["']"""                             # ... joined as a pathlib path
    r"|(?<![\w.])/work/"                                   # any absolute path into /work
)
URL = re.compile(r"[a-z][a-z0-9+.-]*://\S+", re.IGNORECASE)
MD_LINK = re.compile(r"\[[^\]\n]*\]\(([^)\s]+)\)")
MD_MENTION = re.compile(r"(?<![\w./:*{}-])((?:[\w.-]+/[\w.-]+:)?[\w./*{}-]*\.md)(?![\w-])")
OTHER_REPO = re.compile(r"^[\w.-]+/[\w.-]+:")
SECTION_CITE = re.compile(
    r"(?<![\w./-])((?:docs/)?[\w-]+\.md)((?:\s*(?:,|/|–|-|and)?\s*§\d+(?:\.\d+)*)+)")
ANCHOR_CITE = re.compile(r"(?<![\w./-])((?:docs/)?[\w-]+\.md)#([\w-]+)")
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")


def tracked_files() -> list[str]:
    out = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True,
                         check=True)
    return [f for f in out.stdout.splitlines() if (REPO / f).is_file()]


def scanned_texts() -> dict[str, str]:
    """path -> text of every tracked file that is text and ours to change."""
    texts = {}
    for f in tracked_files():
        if any(f.startswith(d) and not f.endswith("PROVENANCE.md") for d in NOT_SCANNED):
            continue
        try:
            texts[f] = (REPO / f).read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
    return texts


def resolve(mention: str, where: str, tracked: set[str]) -> str | None:
    """The tracked file a document mention in file `where` means, or None."""
    name = mention.split("#", 1)[0]
    if "/" not in name:
        hits = sorted(f for f in tracked if PurePosixPath(f).name == name)
        return hits[0] if hits else None
    for base in (PurePosixPath("."), PurePosixPath(where).parent):
        parts: list[str] = []
        for p in (base / name).parts:
            if p == "..":
                if not parts:
                    break
                parts.pop()
            elif p != ".":
                parts.append(p)
        else:
            if "/".join(parts) in tracked:
                return "/".join(parts)
    return None


def outside_references(where: str, text: str) -> list[str]:
    return [f"{where}:{text.count(chr(10), 0, m.start()) + 1}: {m.group(0)!r} is outside the "
            "repository" for m in OUTSIDE.finditer(text)]


def missing_documents(where: str, text: str, tracked: set[str]) -> list[str]:
    """Markdown links and bare `.md` mentions in `text` that name no tracked file."""
    problems = []
    text = URL.sub(" ", text)
    for n, line in enumerate(text.splitlines(), 1):
        targets = [m.group(1) for m in MD_LINK.finditer(line) if not m.group(1).startswith("#")]
        targets += [m.group(1) for m in MD_MENTION.finditer(line)]
        for t in targets:
            bare = t.split("#", 1)[0]
            if (not bare or any(c in bare for c in "*{}") or OTHER_REPO.match(bare)
                    or bare in THIRD_PARTY_DOCS or bare.startswith(("mailto:", "<"))):
                continue
            if resolve(t, where, tracked) is None:
                problems.append(f"{where}:{n}: {t!r} is not a file of the repository")
    return sorted(set(problems))


def slug(title: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", title.lower()).replace(" ", "-")


def headings(text: str) -> tuple[set[str], set[str]]:
    """(section numbers, anchors) of a markdown text, code blocks left out."""
    numbers, anchors, in_code = set(), set(), False
    for line in text.splitlines():
        if line.startswith("```"):
            in_code = not in_code
            continue
        m = HEADING.match(line)
        if in_code or not m:
            continue
        title = m.group(2)
        anchors.add(slug(title))
        num = re.match(r"(\d+(?:\.\d+)*)\.?\s", title + " ")
        if num:
            numbers.add(num.group(1))
    return numbers, anchors


def missing_sections(where: str, text: str, tracked: set[str],
                     read=lambda f: (REPO / f).read_text(encoding="utf-8")) -> list[str]:
    """`doc.md §N` and `doc.md#anchor` citations whose section or anchor the doc lacks."""
    problems = []
    text = URL.sub(" ", text)
    for rx, kind in ((SECTION_CITE, "§"), (ANCHOR_CITE, "#")):
        for m in rx.finditer(text):
            doc = resolve(m.group(1), where, tracked)
            if doc is None:
                continue  # reported by missing_documents
            numbers, anchors = headings(read(doc))
            wanted = re.findall(r"§(\d+(?:\.\d+)*)", m.group(2)) if kind == "§" else [m.group(2)]
            have = numbers if kind == "§" else anchors
            line = text.count("\n", 0, m.start()) + 1
            problems += [f"{where}:{line}: {doc} has no section {kind}{w}"
                         for w in wanted if w not in have]
    return problems


def test_the_scan_covers_code_docs_tests_and_provenance() -> None:
    wanted = {"README.md", "docs/maths.md", "agent/config.py", "mocap/csv_replay.py",
              "tests/test_csv_replay.py", "tests/fixtures/PROVENANCE.md",
              "agent/log/foxglove_schemas/PROVENANCE.md"}
    assert wanted <= set(scanned_texts())


def test_no_tracked_file_points_outside_the_repository() -> None:
    problems = [p for f, t in scanned_texts().items() for p in outside_references(f, t)]
    assert not problems, "\n".join(problems)


def test_every_named_markdown_document_is_in_the_repository() -> None:
    tracked = set(tracked_files())
    problems = [p for f, t in scanned_texts().items() for p in missing_documents(f, t, tracked)]
    assert not problems, "\n".join(problems)


def test_every_cited_section_and_anchor_exists() -> None:
    tracked = set(tracked_files())
    problems = [p for f, t in scanned_texts().items() for p in missing_sections(f, t, tracked)]
    assert not problems, "\n".join(problems)


def test_fixtures_are_the_bytes_their_provenance_names() -> None:
    provenance = (FIXTURES / "PROVENANCE.md").read_text(encoding="utf-8")
    named = dict(re.findall(r"^## `([^`]+)`.*?\*\*sha256:\*\* `([0-9a-f]{64})`", provenance,
                            re.MULTILINE | re.DOTALL))
    present = {p.name for p in FIXTURES.iterdir()} - {"PROVENANCE.md", ".gitattributes"}
    unnamed = present - set(named) - set(re.findall(r"`([^`/]+\.txt)`", provenance))
    assert not unnamed, f"fixtures without provenance: {sorted(unnamed)}"
    assert named, "no sha256 found in tests/fixtures/PROVENANCE.md"
    for name, digest in named.items():
        assert hashlib.sha256((FIXTURES / name).read_bytes()).hexdigest() == digest, name


# --- the scanner itself ---------------------------------------------------------------------

TRACKED = {"README.md", "docs/maths.md", "docs/vicon.md", "tests/fixtures/PROVENANCE.md"}
DOCS = {"docs/maths.md": "# M\n\n## 1. One\n\n### 1.2 Two\n",
        "docs/vicon.md": "# V\n\n### UDP datagram\n\n```\n# not a heading\n```\n",
        "README.md": "# R\n"}


@pytest.mark.parametrize("text", [
    "see ../shared/fixtures/x.json", "from /work/shared/reference/notes", "/work/main/x.py",
    'REPO.parent / "shared" / "fixtures"', "the shared/reference folder",
])
def test_scanner_flags_paths_outside(text: str) -> None:
    assert outside_references("x.py", text)


@pytest.mark.parametrize(("text", "bad"), [
    ("(algorithm.md §1.3)", True),
    ("see [the notes](../notes/algorithm.md)", True),
    ("docs/missing.md", True),
    ("docs/maths.md §1.2 and maths.md", False),
    ("[maths](maths.md) from docs/vicon.md", False),
    ("`docs/*.md` and `foxglove_schemas/*.md`", False),
    ("PaulT95/Import_Vicon_Data:README.md", False),
    ("https://example.org/guide.md", False),
    ("pyomeca's LICENSE.md", False),
    ("shared memory, a shared session", False),
])
def test_scanner_flags_missing_documents(text: str, bad: bool) -> None:
    where = "docs/vicon.md" if "[maths](" in text else "agent/x.py"
    assert bool(missing_documents(where, text, TRACKED)) is bad


@pytest.mark.parametrize(("text", "bad"), [
    ("docs/maths.md §1", False), ("docs/maths.md §1.2/§1", False),
    ("docs/maths.md §1.3", True), ("docs/maths.md §1–§2", True),
    ("docs/vicon.md#udp-datagram", False), ("docs/vicon.md#not-a-heading", True),
    ("docs/vicon.md#csv", True),
])
def test_scanner_flags_missing_sections(text: str, bad: bool) -> None:
    assert bool(missing_sections("x.py", text, TRACKED, read=DOCS.__getitem__)) is bad
