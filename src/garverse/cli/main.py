"""``garverse`` command: one subcommand per stage.

Each subcommand is a module ``garverse.cli.<name>`` with ``add_parser(subparsers)`` and
``run(args) -> int``. Errors a user can fix (bad input) are raised as ``ValueError`` / ``OSError``
subclasses by the stages and turned into one clear line on stderr and exit status 2 here.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

COMMANDS = ("synth", "preview", "register", "evaluate", "body", "reconstruct", "train")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="garverse", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMANDS:
        module = importlib.import_module(f"garverse.cli.{name}")
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.run(args) or 0)
    except (ValueError, OSError) as exc:
        print(f"garverse {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"garverse {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
