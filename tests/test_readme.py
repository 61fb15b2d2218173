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
