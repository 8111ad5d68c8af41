"""README.md and docs/: every relative link resolves, and the README stays a front door.

A link resolves when its file exists inside the repository and its `#anchor`, where it has one and
points into a markdown file, is the GitHub slug of a heading of that file. The markdown files checked
are README.md, docs/*.md and every other markdown file of the repository they link to.
"""
from __future__ import annotations

import argparse
import re
from pathlib import Path
from urllib.parse import unquote

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
MAX_README_LINES = 260

_FENCE = re.compile(r"^ {0,3}(`{3,}|~{3,})")
_CODE_SPAN = re.compile(r"(`+)(?!`)(.+?)(?<!`)\1(?!`)", re.S)
_LINK = re.compile(r"!?\[((?:[^\[\]]|\[[^\[\]]*\])*)\]\(\s*(<[^>\n]*>|[^)\s]+)(?:\s+(?:\"[^\"]*\"|'[^']*'))?\s*\)")
_REF_DEF = re.compile(r"^ {0,3}\[[^\]]+\]:\s*(<[^>\n]*>|\S+)", re.M)
_HEADING = re.compile(r"^ {0,3}(#{1,6})[ \t]+(.*?)(?:[ \t]+#+)?[ \t]*$")
_HTML_ANCHOR = re.compile(r"<a\s[^>]*(?:name|id)=\"([^\"]+)\"", re.I)
_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:|^//")


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: its text lowercased, punctuation but '-' and '_' dropped, spaces to '-'."""
    text = re.sub(r"!?\[((?:[^\[\]]|\[[^\[\]]*\])*)\]\([^)]*\)", r"\1", heading)  # a link counts by its text
    text = re.sub(r"<[^>]+>", "", text)  # inline HTML
    text = re.sub(r"[^\w\- ]", "", text.strip().lower())
    return text.replace(" ", "-")


def _split(text: str) -> tuple[list[str], list[str]]:
    """(heading texts, prose paragraphs), both outside fenced code blocks."""
    headings, paragraphs, para, fence = [], [], [], None
    for line in text.splitlines():
        m = _FENCE.match(line)
        if fence:
            if m and m.group(1)[0] == fence[0] and len(m.group(1)) >= len(fence):
                fence = None
            continue
        if m:
            fence = m.group(1)
            paragraphs.append("\n".join(para))
            para = []
            continue
        h = _HEADING.match(line)
        if h:
            headings.append(h.group(2))
        if line.strip():
            para.append(line)
        else:
            paragraphs.append("\n".join(para))
            para = []
    paragraphs.append("\n".join(para))
    return headings, [p for p in paragraphs if p]


def anchors(path: Path) -> set[str]:
    """Every anchor GitHub gives a markdown file: its headings' slugs (repeats numbered -1, -2, ...) and HTML anchors."""
    text = path.read_text(encoding="utf-8")
    headings, _ = _split(text)
    seen: dict[str, int] = {}
    out = set()
    for h in headings:
        s = slug(h)
        n = seen.get(s, 0)
        seen[s] = n + 1
        out.add(s if n == 0 else f"{s}-{n}")
    out.update(_HTML_ANCHOR.findall(text))
    return out


def links(path: Path) -> list[str]:
    """The link targets of a markdown file, in order: inline links and images, and reference definitions,
    outside code blocks and code spans."""
    _, paragraphs = _split(path.read_text(encoding="utf-8"))
    out = []
    for p in paragraphs:
        p = _CODE_SPAN.sub("", p)
        out += [t.strip("<>") for t in _REF_DEF.findall(p)]
        out += [m.group(2).strip("<>") for m in _LINK.finditer(p)]
    return out


def check(files: list[Path], root: Path) -> tuple[list[str], set[Path]]:
    """(every broken relative link as 'FILE: TARGET: why', every markdown file checked). Markdown files
    of the repository that the given files link to are checked too."""
    root = root.resolve()
    problems: list[str] = []
    todo = [f.resolve() for f in files]
    done: set[Path] = set()
    anchor_cache: dict[Path, set[str]] = {}
    while todo:
        f = todo.pop()
        if f in done:
            continue
        done.add(f)
        rel = f.relative_to(root)
        for target in links(f):
            if not target or _SCHEME.match(target):
                continue  # an external address (http:, mailto:, ...): not checked here
            path_part, _, anchor = target.partition("#")
            path_part = unquote(path_part)
            if not path_part:
                dest = f
            elif path_part.startswith("/"):
                dest = (root / path_part.lstrip("/")).resolve()
            else:
                dest = (f.parent / path_part).resolve()
            if dest != root and root not in dest.parents:
                problems.append(f"{rel}: {target}: outside the repository")
                continue
            if not dest.exists():
                problems.append(f"{rel}: {target}: no such file")
                continue
            if dest.suffix.lower() == ".md" and dest.is_file():
                todo.append(dest)
                if anchor:
                    if dest not in anchor_cache:
                        anchor_cache[dest] = anchors(dest)
                    if unquote(anchor) not in anchor_cache[dest]:
                        problems.append(f"{rel}: {target}: no heading of {dest.relative_to(root)} has the anchor "
                                        f"#{anchor}")
    return problems, done


def _pages() -> list[Path]:
    return sorted(DOCS.glob("*.md"))


def test_every_relative_link_resolves():
    files = [README, *_pages()]
    problems, checked = check(files, ROOT)
    assert set(f.resolve() for f in files) <= checked
    assert not problems, "broken links:\n" + "\n".join(problems)


def test_readme_is_a_front_door():
    n = len(README.read_text(encoding="utf-8").splitlines())
    assert n <= MAX_README_LINES, f"README.md has {n} lines; the details belong in docs/ (at most {MAX_README_LINES})"


def test_readme_links_every_docs_page():
    linked = set()
    for target in links(README):
        path_part = unquote(target.partition("#")[0])
        if path_part and not _SCHEME.match(target):
            linked.add((README.parent / path_part).resolve())
    pages = _pages()
    assert pages, "docs/ holds no pages"
    missing = [p.name for p in pages if p.resolve() not in linked]
    assert not missing, f"README.md links no docs page {missing}"


def test_readme_has_a_paragraph_for_every_command():
    from datagen.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    text = README.read_text(encoding="utf-8")
    missing = [name for name in sorted(sub.choices) if f"**`datagen {name}`**" not in text]
    assert not missing, f"README.md has no paragraph for {missing}"


def test_stage_pages_open_with_the_commands_and_end_with_the_measurements():
    for page in _pages():
        if page.name == "index.md":
            continue
        level2 = [m.group(2) for m in (_HEADING.match(ln) for ln in page.read_text(encoding="utf-8").splitlines())
                  if m and m.group(1) == "##"]
        assert level2, f"{page.name} has no sections"
        assert level2[0] == "Commands", f"{page.name}: the first section is {level2[0]!r}, not 'Commands'"
        assert level2[-1] == "Measurements", f"{page.name}: the last section is {level2[-1]!r}, not 'Measurements'"


def test_slugs_follow_github():
    assert slug("Twins from the markers' influence region (`render.twins`, `--twins`)") == \
        "twins-from-the-markers-influence-region-rendertwins---twins"
    assert slug("The built-in estimators: `datagen train` / `datagen predict`") == \
        "the-built-in-estimators-datagen-train--datagen-predict"
    assert slug("Training data for a BOP dataset (`--bop-dataset`, `objects.bop_dataset`)") == \
        "training-data-for-a-bop-dataset---bop-dataset-objectsbop_dataset"
    assert slug("See [the README](../README.md) ±5 °") == "see-the-readme-5-"


def test_the_check_finds_broken_links(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "pic.png").write_bytes(b"")
    (tmp_path / "docs" / "b.md").write_text("# Page B\n\n## Same\n\n## Same\n\nBack to [a](../a.md#no-such).\n")
    (tmp_path / "a.md").write_text(
        "# Page A\n\n## Real captures: `datagen capture`\n\n"
        "Good: [b](docs/b.md#same-1), [here](#real-captures-datagen-capture), ![p](pic.png),\n"
        "[wrapped\ntext](docs/b.md#page-b), [web](https://example.org/x.md), [top](/docs/b.md).\n\n"
        "Bad: [gone](docs/missing.md), [anchor](docs/b.md#same-2), ![img](docs/pic.png).\n\n"
        "Not links: `[code](nowhere.md)`\n\n```\n[fenced](nowhere.md)\n```\n\n[ref]: docs/none.md\n")
    problems, checked = check([tmp_path / "a.md"], tmp_path)
    assert (tmp_path / "docs" / "b.md").resolve() in checked  # followed the link to another page
    got = sorted(p.split(": ")[1] for p in problems)
    assert got == sorted(["docs/missing.md", "docs/b.md#same-2", "docs/pic.png", "docs/none.md",
                          "../a.md#no-such"]), problems
