"""The layering (docs/architecture.md): library code never imports the command-line layer ``lalo.cli``."""
from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "lalo"


def _cli_imports(path: Path) -> list[str]:
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                 else [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else [])
        out += [f"{path.relative_to(SRC.parent)}:{node.lineno} imports {n}" for n in names
                if n == "lalo.cli" or n.startswith("lalo.cli.")]
    return out


def test_no_library_module_imports_cli():
    library = [p for p in SRC.rglob("*.py") if "cli" not in p.relative_to(SRC).parts]
    assert len(library) > 20
    offenders = [hit for p in library for hit in _cli_imports(p)]
    assert not offenders, offenders
