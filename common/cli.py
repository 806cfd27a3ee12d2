"""The ``rangeteach`` command: subcommands come from the packages that own them.

Each package declares its subcommands as ``rangeteach.commands`` entry points (see
pyproject.toml); an entry point is a ``register(subparsers)`` function that adds a
parser whose ``run`` default does the work. This keeps ``common`` free of imports of
``edge`` and ``trainer``.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from importlib.metadata import entry_points

from common.data.mcaplog import DatasetError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rangeteach",
        description="Robots that teach their own 2D-LiDAR person detector with their camera.",
    )
    parser.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ERROR")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for ep in sorted(entry_points(group="rangeteach.commands"), key=lambda e: e.name):
        ep.load()(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    try:
        code: int = args.run(args)
    except KeyboardInterrupt:
        return 130
    except (ValueError, OSError, DatasetError) as exc:
        # Bad configs, files and data are the user's to fix: say what, not where in the code.
        logging.getLogger("rangeteach").debug("failed", exc_info=True)
        print(f"rangeteach {args.command}: error: {exc}", file=sys.stderr)
        return 2
    return code


if __name__ == "__main__":
    sys.exit(main())
