"""What an installed tracker (``pip install .``, the systemd README's way, not only ``-e``) carries.

The scenario library lived in config/scenarios, outside every package: an installed tracker had no
scenarios, so its embedded default (a simulated rig on ``arm_abduction``), ``tracker simulate`` and
``tracker eval`` failed ("no scenario named 'arm_abduction'; known: "). Building a wheel here would
need setuptools' wheel support fetched from the network, so the test takes the package-data globs of
pyproject.toml as setuptools does (glob within each package's directory) and requires every data file
of the packages to be matched.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from tracker.simulation.scenario import SCENARIO_DIR

ROOT = Path(__file__).resolve().parents[1]


def _package_of(path: Path) -> Path:
    d = path.parent
    while not (d / "__init__.py").is_file():
        d = d.parent
        assert d != ROOT, f"{path} lies in no package"
    return d


def test_every_data_file_of_the_packages_is_package_data():
    doc = tomllib.loads((ROOT / "pyproject.toml").read_text())
    package_data = doc["tool"]["setuptools"]["package-data"]
    tops = [p.rstrip("*") for p in doc["tool"]["setuptools"]["packages"]["find"]["include"]]
    data_files = [f for top in tops for f in (ROOT / top).rglob("*")
                  if f.is_file() and f.suffix not in (".py", ".pyc")]
    missing = []
    for f in data_files:
        pkg_dir = _package_of(f)
        pkg = ".".join(pkg_dir.relative_to(ROOT).parts)
        patterns = package_data.get("*", []) + package_data.get(pkg, [])
        if not any(f in pkg_dir.glob(pattern) for pattern in patterns):
            missing.append(str(f.relative_to(ROOT)))
    assert not missing, f"not in the wheel (pyproject.toml [tool.setuptools.package-data]): {missing}"
    assert SCENARIO_DIR.is_relative_to(ROOT / "tracker")
    assert {f.name for f in data_files if f.parent == SCENARIO_DIR} >= {"arm_abduction.toml", "README.md"}
