"""The layers the architecture promises, as import-linter contracts (pyproject.toml).

The tree keeps them, and each contract breaks on a bad import in a copy of the tree and
names the offending import.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "edge", "trainer", "experiments", "bench", "demo")
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")

# (module, what a line appended to it imports, a contract that then breaks)
BAD_IMPORTS = [
    ("edge/cache.py", "trainer.registry", "edge and trainer are independent"),
    ("trainer/spool.py", "edge.recorder", "edge and trainer are independent"),
    ("common/data/frame.py", "trainer.losses", "common imports neither the services"),
    ("common/perception/cutout.py", "common.wire.keys", "common in layers"),
    ("common/sim/world.py", "common.wire.bus", "common in layers"),
    ("common/data/sync.py", "common.perception.detection", "common in layers"),
    ("trainer/losses.py", "experiments.paper", "the services never import them"),
    ("bench/sim_speed.py", "demo.session", "none imports another"),
]


def lint_imports(root: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "COLUMNS": "200"}  # no wrapped lines in the report
    return subprocess.run(
        [str(LINT_IMPORTS), "--no-cache", "--no-logo"],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def test_the_tree_keeps_every_contract() -> None:
    result = lint_imports(ROOT)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


@pytest.mark.parametrize(("path", "imported", "contract"), BAD_IMPORTS)
def test_a_bad_import_breaks_its_contract_and_is_named(
    tmp_path: Path, path: str, imported: str, contract: str
) -> None:
    for package in PACKAGES:
        shutil.copytree(
            ROOT / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__")
        )
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    with (tmp_path / path).open("a") as module:
        module.write(f"import {imported}\n")

    result = lint_imports(tmp_path)  # lint-imports reads the packages in its folder first
    importer = path.removesuffix(".py").replace("/", ".")
    assert result.returncode != 0, result.stdout
    broken = [line for line in result.stdout.splitlines() if line.endswith(" BROKEN")]
    assert any(contract in line for line in broken), result.stdout
    named = re.compile(rf"^-\s+{re.escape(importer)} -> {re.escape(imported)} \(l\.\d+\)$", re.M)
    assert named.search(result.stdout), result.stdout
