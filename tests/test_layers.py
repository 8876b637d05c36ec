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
    """`tracker --help` lists every command; it loads their modules, not the configuration and the
    estimators behind `run`, `record` and `config` (imported when one of them runs)."""
    import subprocess
    import sys

    probe = ("import sys; from tracker.cli import build_parser; text = build_parser().format_help(); "
             "print('run' in text and 'COMMAND' in text, 'tracker.config' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert r.stdout.split("\n")[0] == "True False", (r.stdout, r.stderr[-2000:])


def test_a_command_imports_only_its_own_modules():
    """`tracker status` (a monitoring check, every few seconds on a battery-powered PC) imports neither
    scipy nor the estimators (the CLI used to import every command's modules: 2 s of a core per
    check, now 0.3 s); an unknown command is still told with the list of all of them."""
    import subprocess
    import sys

    probe = (
        "import sys; from tracker.cli import main; "
        "rc = main(['status', '--connect', 'tcp/127.0.0.1:1', '--timeout', '0.2']); "
        "heavy = ('scipy', 'vqf', 'tracker.config', 'tracker.pipeline'); "
        "print(rc, sorted(m for m in heavy if m in sys.modules))"
    )
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert r.stdout.split("\n")[0] == "69 []", (r.stdout, r.stderr[-2000:])
    r = subprocess.run([sys.executable, "-m", "tracker", "stauts"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "invalid choice: 'stauts'" in r.stderr and "'status'" in r.stderr, r.stderr
