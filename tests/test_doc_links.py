"""Internal links in the Markdown docs: every relative link names a file of the repository, and
every ``#anchor`` a heading (GitHub's slugs) or an explicit ``<a id=...>`` of the file it points at.

Checked: README.md, DEVELOPERS.md and every Markdown file under docs/ and leaderboard/. Links
inside fenced code blocks and inline code spans are not links. A doc named in backticks
(``docs/<name>.md`` or an upper-case name such as ``DESIGN.md``) that names no file of the
repository is flagged too, since readers follow those by hand.
"""

from __future__ import annotations

import re
import unicodedata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted({ROOT / "README.md", ROOT / "DEVELOPERS.md", *(ROOT / "docs").rglob("*.md"),
               *(ROOT / "leaderboard").rglob("*.md")})
DOCS = [p for p in DOCS if p.is_file()]

FENCE = re.compile(r"^\s*(```|~~~)")
INLINE_CODE = re.compile(r"(`+)(.+?)\1")
# [text](target "title") and ![alt](target); text may hold one level of brackets (image links)
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*<?([^)\s>]*)>?(?:\s+\"[^\"]*\")?\s*\)")
REF_DEF = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+.*)?$")
HTML_ANCHOR = re.compile(r"<a\s+(?:name|id)\s*=\s*\"([^\"]+)\"", re.I)
HEADING = re.compile(r"^\s{0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
# a doc named in backticks: docs/<name>.md, or an upper-case name such as DESIGN.md (not outputs like tables.md)
BACKTICK_DOC = re.compile(r"^(?:docs/[\w.-]+|(?:[\w.-]+/)*[A-Z][A-Z0-9_-]*)\.md$")


def _prose_lines(text: str):
    """(line number, line) outside fenced code blocks."""
    fenced = False
    for n, line in enumerate(text.splitlines(), 1):
        if FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            yield n, line


def github_slug(heading: str) -> str:
    """The anchor GitHub gives a heading: its rendered text lower-cased, with everything but letters,
    digits, spaces, hyphens and underscores dropped and spaces turned into hyphens."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)      # links and images: their text
    text = re.sub(r"<[^>]+>", "", text)                             # inline HTML
    text = text.replace("`", "").replace("*", "")
    out = []
    for ch in text.lower():
        cat = unicodedata.category(ch)
        if ch in " -_" or cat[0] in "LN":
            out.append("-" if ch == " " else ch)
    return "".join(out)


def anchors(path: Path) -> set[str]:
    """Every anchor a reader can link to in ``path`` (GitHub numbers repeated headings -1, -2, ...)."""
    seen: dict[str, int] = {}
    found: set[str] = set()
    for _, line in _prose_lines(path.read_text(encoding="utf-8")):
        found.update(a.lower() for a in HTML_ANCHOR.findall(line))
        m = HEADING.match(line)
        if not m:
            continue
        slug = github_slug(m.group(2))
        k = seen.get(slug, 0)
        seen[slug] = k + 1
        found.add(slug if k == 0 else f"{slug}-{k}")
    return found


def links(path: Path) -> list[tuple[int, str]]:
    """(line, target) of every link in the prose of ``path``."""
    out = []
    for n, line in _prose_lines(path.read_text(encoding="utf-8")):
        bare = INLINE_CODE.sub(lambda m: " " * len(m.group(0)), line)
        out += [(n, t) for t in LINK.findall(bare)]
        m = REF_DEF.match(bare)
        if m:
            out.append((n, m.group(1)))
    return out


def problems(path: Path) -> list[str]:
    probs = []
    rel = path.relative_to(ROOT)
    for n, target in links(path):
        if not target or re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I):   # http:, mailto:, ...
            continue
        file_part, _, anchor = target.partition("#")
        dest = (path.parent / file_part).resolve() if file_part else path
        where = f"{rel}:{n}: link {target!r}"
        if file_part.startswith("/"):
            probs.append(f"{where}: absolute path (GitHub resolves it against the site, not the repository)")
            continue
        if not dest.is_relative_to(ROOT):
            probs.append(f"{where}: points outside the repository")
            continue
        if not dest.exists():
            probs.append(f"{where}: {dest.relative_to(ROOT)} does not exist")
            continue
        if anchor and dest.suffix == ".md" and anchor.lower() not in anchors(dest):
            probs.append(f"{where}: no heading or anchor #{anchor} in {dest.relative_to(ROOT)}")
    for n, line in _prose_lines(path.read_text(encoding="utf-8")):
        for m in INLINE_CODE.finditer(line):
            name = m.group(2).strip()
            if BACKTICK_DOC.match(name):
                candidates = [path.parent / name, ROOT / name]
                if not any(c.resolve().is_file() and c.resolve().is_relative_to(ROOT) for c in candidates):
                    probs.append(f"{rel}:{n}: `{name}` names no file of the repository")
    return probs


def test_the_docs_are_found():
    names = {p.relative_to(ROOT).as_posix() for p in DOCS}
    assert {"README.md", "docs/evaluation.md"} <= names


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_internal_links_resolve(doc):
    probs = problems(doc)
    assert not probs, "broken internal links:\n" + "\n".join(probs)


def test_the_checker_catches_broken_links_and_anchors(tmp_path, monkeypatch):
    monkeypatch.setattr(f"{__name__}.ROOT", tmp_path)
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "a.md").write_text("# Title\n\n## The `code` *part* (v1.1)\n\n## Title\n", encoding="utf-8")
    doc = tmp_path / "README.md"
    doc.write_text(
        "# Top\n"
        "[ok](docs/a.md) [ok](docs/a.md#title) [ok](docs/a.md#the-code-part-v11) [ok](docs/a.md#title-1)\n"
        "[ok](#top) [ok](https://example.org/x.md) ![ok](docs/) `docs/a.md`\n"
        "[missing](docs/b.md) [bad anchor](docs/a.md#nope) [bad self](#nowhere) [outside](../x.md)\n"
        "`DESIGN.md`\n"
        "```\n[in code](nothere.md)\n```\n"
        "`[in code](nothere.md)`\n",
        encoding="utf-8")
    probs = problems(doc)
    assert len(probs) == 5, probs
    for word in ("docs/b.md does not exist", "#nope", "#nowhere", "outside the repository", "`DESIGN.md`"):
        assert any(word in p for p in probs), (word, probs)


@pytest.mark.parametrize("heading, slug", [
    ("Agreement with the paper", "agreement-with-the-paper"),
    ("Comparison under the paper protocol (task data 1.0)", "comparison-under-the-paper-protocol-task-data-10"),
    ("`srdp-export lerobot`: LeRobot v3", "srdp-export-lerobot-lerobot-v3"),
    ("HIL and ACP", "hil-and-acp"),
    ("Layout of [meta/](x)", "layout-of-meta"),
])
def test_github_slugs(heading, slug):
    assert github_slug(heading) == slug
