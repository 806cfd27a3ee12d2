"""The ``rangeteach`` command: the one place its tree of sub-commands is built.

    rangeteach sim [export]                         common/sim/cli.py, common/sim/export.py
    rangeteach sim serve                            common/sim_ros2/cli.py
    rangeteach convert                              common/data/cli.py
    rangeteach eval                                 common/perception/cli.py
    rangeteach eval-tracks                          common/perception/tracking/cli.py
    rangeteach models import-reference|export-onnx  common/perception/cli.py
    rangeteach models list|show|rollback|pin|unpin  common/wire/cli.py
    rangeteach models promote|halt|new-key          common/wire/cli.py
    rangeteach pki init|issue|router-config         common/wire/cli.py
    rangeteach status                               common/wire/cli.py
    rangeteach train, rangeteach pseudo-labels      trainer/cli.py
    rangeteach experiment paper                     experiments/cli.py
    rangeteach demo                                 demo/cli.py

Every sub-command lives in the ``cli.py`` of the room it drives, as a ``register(...)``
function that adds its parser with a ``run`` default doing the work. The commands of
``common``'s rooms are wired here directly; the packages ``common`` must not import
(``trainer``, ``experiments``, ``demo``) declare theirs as ``rangeteach.commands`` entry
points in pyproject.toml, found by name at run time.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence
from functools import partial
from importlib.metadata import entry_points
from typing import Any

from common.data import cli as data_cli
from common.data.mcaplog import DatasetError
from common.perception import cli as perception_cli
from common.perception.tracking import cli as tracking_cli
from common.sim import cli as sim_cli
from common.sim.scenarios import jrdb_like
from common.sim.simulation import place_scans
from common.sim_ros2 import cli as sim_ros2_cli
from common.wire import cli as wire_cli

Register = Callable[[Any], None]  # adds a command to argparse sub-parsers

# The optional dependencies, by the extra of pyproject.toml that installs each: a robot's
# base install (rangeteach[edge]) has none of them.
EXTRA_OF = {
    "tqdm": "trainer",
    "matplotlib": "trainer",
    "motmetrics": "trainer",
    "onnx": "onnx",
    "onnxruntime": "onnx",
}

MODELS_DESCRIPTION = """\
``rangeteach models``: detector weights in the project's format.

The registry actions (``list``, ``show``, ``rollback``, ``pin``, ``unpin``) query a
trainer's model registry over Zenoh (``common.wire.cli``).

``import-reference`` converts a checkpoint released with the paper's code (a torch pickle,
read with ``weights_only``: it cannot run code) into a weights directory
(``model.safetensors`` + ``manifest.json``), the only format the edge accepts.
"""


def register_models(subparsers: Any) -> None:
    """``rangeteach models``: offline actions from perception, registry actions from the wire."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "models", help="manage detector weights", description=MODELS_DESCRIPTION
    )
    actions = parser.add_subparsers(dest="models_command", required=True, metavar="ACTION")
    perception_cli.register_import_reference(actions)
    perception_cli.register_export_onnx(actions, simulated=partial(place_scans, jrdb_like()))
    wire_cli.register_registry_actions(actions)


def commands() -> dict[str, Register]:
    """Every sub-command by name: common's own, then the entry points of the other packages."""
    found: dict[str, Register] = {
        "convert": data_cli.register_convert,
        "eval": perception_cli.register_eval,
        "eval-tracks": tracking_cli.register,
        "models": register_models,
        "pki": wire_cli.register_pki,
        "status": wire_cli.register_status,
        "sim": partial(sim_cli.register, actions=(sim_ros2_cli.register_serve,)),
    }
    for ep in entry_points(group="rangeteach.commands"):
        if ep.name in found:
            raise RuntimeError(f"two packages register `rangeteach {ep.name}`")
        try:
            found[ep.name] = ep.load()
        except ModuleNotFoundError as err:  # an install without the package's extra
            found[ep.name] = partial(register_unavailable, ep.name, needs_extra(err))
    return found


def needs_extra(err: ModuleNotFoundError) -> str:
    """What to install for the module ``err`` did not find."""
    module = (err.name or "?").split(".")[0]
    return f"needs {module}: pip install 'rangeteach[{EXTRA_OF.get(module, 'dev')}]'"


def register_unavailable(name: str, reason: str, subparsers: Any) -> None:
    """``rangeteach NAME`` listed, and refused with what to install, on this install."""
    # No option prefix: whatever follows the command is taken, whatever it looks like.
    parser = subparsers.add_parser(
        name, help=f"(not installed: {reason})", add_help=False, prefix_chars="\0"
    )
    parser.add_argument("rest", nargs="*")
    parser.set_defaults(run=partial(_refuse, reason))


def _refuse(reason: str, args: argparse.Namespace) -> int:
    print(f"rangeteach {args.command}: {reason}", file=sys.stderr)
    return 2


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rangeteach",
        description="Robots that teach their own 2D-LiDAR person detector with their camera.",
    )
    parser.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ERROR")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for _name, register in sorted(commands().items()):
        register(subparsers)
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
    except ModuleNotFoundError as exc:  # a command's optional part (a plot) on a slim install
        print(f"rangeteach {args.command}: {needs_extra(exc)}", file=sys.stderr)
        return 2
    except (ValueError, OSError, DatasetError) as exc:
        # Bad configs, files and data are the user's to fix: say what, not where in the code.
        logging.getLogger("rangeteach").debug("failed", exc_info=True)
        print(f"rangeteach {args.command}: error: {exc}", file=sys.stderr)
        return 2
    return code


if __name__ == "__main__":
    sys.exit(main())
