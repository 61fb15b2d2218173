"""Paste benchmark output into the README and the guides in docs/: ``python benchmarks/readme_tables.py``.

Each benchmark's printed markdown is saved under ``docs/benchmarks/`` (for example
``python benchmarks/beyond.py > docs/benchmarks/beyond.md``). In the README a block

    <!-- bench: beyond.md "Noise robustness" -->
    ...
    <!-- /bench -->

(in README.md or a page docs/*.md) is replaced by the section of
``docs/benchmarks/beyond.md`` whose ``## `` heading contains the quoted text (its body, up to
the next ``## `` heading; the heading itself is dropped), by the file's machine line with
``"Machine"``, or by the whole file with ``"*"``. ``--check`` exits 1 when a page is not up to
date.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BLOCK = re.compile(r'(<!-- bench: (\S+) "([^"]+)" -->\n)(.*?)(<!-- /bench -->)', re.S)


def section(text: str, title: str) -> str:
    if title == "*":
        return text.strip("\n") + "\n"
    if title == "Machine":
        line = next((ln for ln in text.splitlines() if ln.startswith("Machine:")), None)
        if line is None:
            raise SystemExit("no machine line")
        return line + "\n"
    parts = re.split(r"^## ", text, flags=re.M)
    for part in parts[1:]:
        head, _, body = part.partition("\n")
        if title in head:
            return body.strip("\n") + "\n"
    raise SystemExit(f"no section whose heading contains {title!r}")


def render(readme: str) -> str:
    def paste(m: re.Match) -> str:
        path = ROOT / "docs" / "benchmarks" / m.group(2)
        try:
            text = path.read_text()
        except OSError as exc:
            raise SystemExit(f"{path}: {exc}") from exc
        return m.group(1) + section(text, m.group(3)) + m.group(5)

    return BLOCK.sub(paste, readme)


def pages() -> list[Path]:
    """The README and the guides under docs/ (not the benchmark pages themselves)."""
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="only report whether the pages are up to date")
    args = ap.parse_args()
    stale = []
    for path in pages():
        old = path.read_text()
        new = render(old)
        if new == old:
            continue
        stale.append(path.relative_to(ROOT))
        if not args.check:
            path.write_text(new)
            print(f"{path.relative_to(ROOT)}: {len(BLOCK.findall(old))} blocks pasted")
    if args.check:
        if stale:
            print("out of date: " + ", ".join(map(str, stale)))
        sys.exit(1 if stale else 0)


if __name__ == "__main__":
    main()
