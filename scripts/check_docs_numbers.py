#!/usr/bin/env python3
"""Check the numbers a page states against the results files it cites, and its relative links.

    python scripts/check_docs_numbers.py                  # README.md's numbers, links of README.md + docs/
    python scripts/check_docs_numbers.py PAGE.md ...      # other pages' numbers
    python scripts/check_docs_numbers.py --no-links PAGE.md

Numbers: every line of a page that links a results file (a linked ``.md`` or ``.csv`` with a
``results`` folder in its path, e.g. ``docs/results/.../summary.md``) is checked against the files
it links, and only against those; the rows of a table also against the files that the paragraph
right above the table (its caption) links. In such a line

* a number with a unit, ``−58 %`` or ``1.22×`` (a range ``1.00–1.22×`` counts as both ends), and a
  number with a decimal point, ``1.71``, must equal a number of a cited file rounded to the digits
  the page gives (``−58 %`` matches ``-58.0 %`` and ``-57.6 %``; signs count: ``−`` and ``-`` are
  minus, the en dash ``–`` only separates a range);
* a score pair ``3 / 0`` (tasks meeting the target / tasks using more energy than the reference)
  must be one row's pair of a score card (``plot.py --target``) in a cited ``.md`` file.

Integers without a unit (seeds, task counts, budgets such as ``100k``), numbers in inline code and
in link targets are not checked. Exit status 1 with one line per mismatch, 0 when all agree.

Links: every relative link and image of README.md and docs/*.md must name an existing file, and
an anchor (``page.md#section``) a heading of that page (GitHub's slugs).
"""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MINUS = "\u2212"
NUM = r"[-\u2212]?\d+(?:\.\d+)?"
LINK = re.compile(r"!?\[([^\]]*)\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
CODE = re.compile(r"`[^`]*`")
NUMTOK = re.compile(rf"(?<![\w.]){NUM}")
AFTER = re.compile(rf"\s?(%|×)|\s?\u2013\s?{NUM}\s?(%|×)|(k\b)")
PAIR = re.compile(r"(?<![\w.])(\d+) / (\d+)(?![\w.])")
SOURCE_NUM = re.compile(r"[-\u2212+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")
SCORE_ROW = re.compile(r"^\|[^|]+\|\s*(\d+)\b[^|]*\|\s*(\d+)\b[^|]*\|\s*\d+\s*\|\s*$")


def _float(s: str) -> float:
    return float(s.replace(MINUS, "-"))


def _decimals(s: str) -> int:
    return len(s.split(".")[1]) if "." in s else 0


def strip(line: str) -> str:
    """The line without inline code and link targets (a link keeps its text)."""
    return LINK.sub(lambda m: m.group(1), CODE.sub(" ", line))


def claims(line: str) -> tuple[list[tuple[str, str]], list[tuple[int, int]]]:
    """(number text, unit) of every checked number of a line, and its score pairs."""
    text = strip(line)
    nums: list[tuple[str, str]] = []
    for m in NUMTOK.finditer(text):
        after = AFTER.match(text, m.end())
        if after and after.group(3):  # 100k: a budget
            continue
        unit = (after.group(1) or after.group(2)) if after else ""
        if unit or "." in m.group(0):
            nums.append((m.group(0), unit))
    pairs = [(int(a), int(b)) for a, b in PAIR.findall(text)]
    return nums, pairs


def cited_results(line: str, page: Path) -> list[Path]:
    out = []
    for m in LINK.finditer(line):
        target = m.group(2).split("#")[0]
        if not target or "://" in target or target.startswith("mailto:"):
            continue
        p = (page.parent / target).resolve()
        if p.suffix in (".md", ".csv") and "results" in p.parts[:-1] and p.is_file():
            out.append(p)
    return out


def source_numbers(path: Path) -> list[float]:
    return [_float(s) for s in SOURCE_NUM.findall(path.read_text(encoding="utf-8"))]


def score_pairs(path: Path) -> set[tuple[int, int]]:
    if path.suffix != ".md":
        return set()
    return {(int(m.group(1)), int(m.group(2))) for ln in path.read_text(encoding="utf-8").splitlines()
            if (m := SCORE_ROW.match(ln.strip()))}


def matches(text: str, values: list[float]) -> bool:
    t, d = _float(text), _decimals(text)
    tol = 0.5 * 10 ** -d + 1e-9 * max(1.0, abs(t))
    return any(abs(v - t) <= tol for v in values)


def scopes(lines: list[str], page: Path) -> list[list[Path]]:
    """The results files each line is checked against: those the line links; a table's rows also
    those of the paragraph right above the table (its caption, blank lines between allowed)."""
    out, caption, table_sources, prev = [], [], None, ""
    for line in lines:
        own = cited_results(line, page)
        if line.lstrip().startswith("|"):
            if table_sources is None:  # the first row: the caption is the paragraph above
                table_sources = caption
            out.append(own + table_sources)
        else:
            table_sources = None
            if line.strip():  # a paragraph's line: a new paragraph after a blank line or a table
                caption = caption + own if prev.strip() and not prev.lstrip().startswith("|") else own
            out.append(own)
        prev = line
    return out


def check_numbers(page: Path) -> list[str]:
    """One message per stated number that none of the line's cited results files holds."""
    errors = []
    lines = page.read_text(encoding="utf-8").splitlines()
    for i, (line, sources) in enumerate(zip(lines, scopes(lines, page)), 1):
        if not sources:
            continue
        sources = list(dict.fromkeys(sources))
        values = [v for s in sources for v in source_numbers(s)]
        pairs = set().union(*(score_pairs(s) for s in sources))
        nums, score = claims(line)
        names = ", ".join(str(s.relative_to(REPO)) if s.is_relative_to(REPO) else str(s) for s in sources)
        for text, unit in nums:
            if not matches(text, values):
                errors.append(f"{page}:{i}: {text}{unit} is in none of {names}")
        for a, b in score:
            if (a, b) not in pairs:
                errors.append(f"{page}:{i}: score {a} / {b} is no score card row of {names}")
    return errors


def slugs(page: Path) -> set[str]:
    """GitHub's anchors of a page's headings (lowercase, punctuation dropped, spaces to '-', -N for repeats)."""
    seen: dict[str, int] = {}
    out = set()
    in_code = False
    for line in page.read_text(encoding="utf-8").splitlines():
        if line.startswith("```"):
            in_code = not in_code
        if in_code or not re.match(r"#{1,6} ", line):
            continue
        slug = re.sub(r"[^\w\- ]", "", line.lstrip("#").strip().lower()).replace(" ", "-")
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def check_links(pages: list[Path]) -> list[str]:
    errors = []
    for page in pages:
        in_code = False
        for i, line in enumerate(page.read_text(encoding="utf-8").splitlines(), 1):
            if line.startswith("```"):
                in_code = not in_code
            if in_code:
                continue
            for m in LINK.finditer(CODE.sub(" ", line)):
                target = m.group(2)
                if "://" in target or target.startswith("mailto:"):
                    continue
                path, _, anchor = target.partition("#")
                dest = (page.parent / path).resolve() if path else page
                if not dest.exists():
                    errors.append(f"{page}:{i}: link {target}: no such file")
                elif anchor and dest.suffix == ".md" and anchor not in slugs(dest):
                    errors.append(f"{page}:{i}: link {target}: no heading with anchor #{anchor}")
    return errors


def default_link_pages(root: Path = REPO) -> list[Path]:
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("pages", nargs="*", type=Path, help="pages whose numbers to check (default README.md)")
    ap.add_argument("--no-links", action="store_true", help="skip the link check of README.md and docs/*.md")
    a = ap.parse_args(argv)
    pages = [p.resolve() for p in a.pages] or [REPO / "README.md"]
    errors = [e for p in pages for e in check_numbers(p)]
    if not a.no_links:
        errors += check_links(default_link_pages())
    for e in errors:
        print(e)
    print(f"check_docs_numbers: {len(errors)} mismatch(es)" if errors else "check_docs_numbers: all numbers and links agree")
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
