"""A command as it runs on a robot's base install (``rangeteach[edge]``): the optional
dependencies of the other roles cannot be imported, whatever this venv holds.

    python -m tests.slim edge-agent ARGS...
    python -m tests.slim rangeteach ARGS...
"""

from __future__ import annotations

import importlib.abc
import sys
from collections.abc import Sequence
from importlib.machinery import ModuleSpec
from types import ModuleType

# What the extras trainer, sim and onnx add to the base install (pyproject.toml), and what
# they pull in.
NOT_INSTALLED = frozenset({"matplotlib", "tqdm", "motmetrics", "pandas", "onnx", "onnxruntime"})


class NotInstalled(importlib.abc.MetaPathFinder):
    """Finds the modules of ``NOT_INSTALLED`` missing, as pip's slim install leaves them."""

    def find_spec(
        self,
        fullname: str,
        path: Sequence[str] | None,
        target: ModuleType | None = None,
    ) -> ModuleSpec | None:
        if fullname.split(".")[0] in NOT_INSTALLED:
            raise ModuleNotFoundError(f"No module named {fullname!r}", name=fullname)
        return None


def main(argv: Sequence[str]) -> int:
    sys.meta_path.insert(0, NotInstalled())
    program, *args = argv
    if program == "edge-agent":
        from edge.main import main as entry
    elif program == "rangeteach":
        from common.cli import main as entry
    else:
        raise SystemExit(f"tests.slim: unknown program {program!r}")
    return entry(args)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
