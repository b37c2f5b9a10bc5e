"""tolerances.py is the one place of the project's tolerances: each is set once."""

from __future__ import annotations

import ast
from collections import Counter
from pathlib import Path

from mandible_scaffold import tolerances


def test_every_tolerance_is_assigned_once():
    tree = ast.parse(Path(tolerances.__file__).read_text())
    names = Counter(t.id for node in tree.body if isinstance(node, (ast.Assign, ast.AnnAssign))
                    for t in (node.targets if isinstance(node, ast.Assign) else [node.target])
                    if isinstance(t, ast.Name))
    assert len(names) > 50
    twice = sorted(n for n, k in names.items() if k > 1)
    assert not twice, f"assigned more than once in tolerances.py (the later one wins silently): {twice}"
