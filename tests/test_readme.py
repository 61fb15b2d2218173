import re
from pathlib import Path

import pytest


def test_readme_python_example_runs():
    src = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    block = re.search(r"## Python\n\n```python\n(.*?)```", src, re.S).group(1)
    ns: dict = {}
    exec(compile(block, "README.md", "exec"), ns)
    assert ns["res"].params["G0"] == pytest.approx(2000.0, rel=0.15)
    assert len(ns["many"]) == 2 and ns["bowl"]["objective"].shape == (21, 21)


def _pages():
    root = Path(__file__).resolve().parent.parent
    return root, [root / "README.md", *sorted((root / "docs").glob("*.md"))]


def test_pasted_benchmark_sections_are_up_to_date():
    import importlib.util

    root, pages = _pages()
    spec = importlib.util.spec_from_file_location("readme_tables", root / "benchmarks" / "readme_tables.py")
    tables = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tables)
    stale = [p.name for p in pages if tables.render(p.read_text()) != p.read_text()]
    assert not stale, f"run python benchmarks/readme_tables.py: {stale}"


def test_links_between_pages_resolve():
    root, pages = _pages()
    missing = []
    for page in pages:
        for target in re.findall(r"\]\(([^)#\s]+)\)", page.read_text()):
            if "://" not in target and not (page.parent / target).exists():
                missing.append(f"{page.name} -> {target}")
    assert not missing
    assert len((root / "README.md").read_text().splitlines()) < 350
