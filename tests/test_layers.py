"""The layers of DESIGN.md: firmware_protocol <- drivers <- tracker, imports downward only."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {
    "firmware_protocol": {"drivers", "tracker", "numpy", "asyncio", "serial", "usb", "zenoh", "scipy"},
    "drivers": {"tracker"},
}


def _imports(path: Path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.lineno, node.module.split(".")[0]


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_imports_go_downward_only(package):
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for lineno, top in _imports(path):
            if top in FORBIDDEN[package]:
                bad.append(f"{path.relative_to(ROOT)}:{lineno} imports {top}")
    assert not bad, "layer violations:\n" + "\n".join(bad)


def test_cli_lists_commands():
    from tracker.cli import build_parser

    text = build_parser().format_help()
    assert "COMMAND" in text
