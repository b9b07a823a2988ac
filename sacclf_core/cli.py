"""The ``sacclf`` command line: ``sacclf simulate | check | train | evaluate | study | sweep | bench``.

Each subcommand lives in its own module under :mod:`sacclf_core.commands` with two functions,
``register(subparsers)`` and ``run(args) -> int``; heavy imports (torch, stable-baselines3)
happen inside ``run`` so that ``sacclf --help`` stays fast. Errors of the package
(:class:`~sacclf_core.errors.SacClfError`) are printed as one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from sacclf_core.errors import SacClfError

#: subcommand name -> module; the order is the order of ``sacclf --help``.
COMMANDS = {
    "simulate": "sacclf_core.commands.simulate",
    "check": "sacclf_core.commands.check",
    "train": "sacclf_core.commands.train",
    "evaluate": "sacclf_core.commands.evaluate",
    "study": "sacclf_core.commands.study",
    "sweep": "sacclf_core.commands.sweep",
    "bench": "sacclf_core.commands.bench",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sacclf", description="SAC-CLF: safe reinforcement learning with a CLF-QP filter."
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log at DEBUG level")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMANDS.values():
        importlib.import_module(module).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        return int(args.run(args) or 0)
    except SacClfError as e:
        print(f"sacclf {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM during a study or sweep (RunsStopped says what was kept)
        print(f"sacclf {args.command}: {str(e) or 'interrupted'}", file=sys.stderr)
        return int(getattr(e, "exit_status", 130))


if __name__ == "__main__":
    sys.exit(main())
