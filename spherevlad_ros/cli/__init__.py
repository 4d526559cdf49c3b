"""`spherevlad` command line: one subcommand per module in this package.

Each module `spherevlad_ros.cli.<name>` defines `register(subparsers) -> None`, which adds its subcommand
and sets `func` (a callable taking the parsed `argparse.Namespace` and returning an exit code). Modules
are discovered, so adding a subcommand never edits this file.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from collections.abc import Sequence

from spherevlad_ros.core.allocator import INFERENCE_HEAP_KEPT, retain_freed_memory


def build_parser() -> argparse.ArgumentParser:
    """Parser with every discovered subcommand."""
    parser = argparse.ArgumentParser(prog="spherevlad", description="SphereVLAD++ place recognition tools.")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `spherevlad` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 0 if args.command is None else 2
    retain_freed_memory(INFERENCE_HEAP_KEPT)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
