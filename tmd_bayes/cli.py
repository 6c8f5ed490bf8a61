"""``tmd-bayes`` command line: dispatches to the modules in :mod:`tmd_bayes.commands`."""

from __future__ import annotations

import argparse
import importlib
import sys

from tmd_bayes._version import __version__
from tmd_bayes.commands import COMMANDS
from tmd_bayes.errors import USER_ERRORS

__all__ = ["main", "build_parser"]


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line and exit status 2, like every other input error
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="tmd-bayes", description="Simulate a shear building with a tuned mass damper under an "
                     "earthquake record (RK4) and design the damper by Bayesian sampling.")
    parser.add_argument("--version", action="version", version=f"tmd-bayes {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMANDS:
        try:
            mod = importlib.import_module(f"tmd_bayes.commands.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"tmd_bayes.commands.{name}":
                continue  # command not built yet
            raise
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except USER_ERRORS as e:
        print(f"tmd-bayes {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"tmd-bayes {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
