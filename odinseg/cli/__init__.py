"""The ``odinseg`` command line (also ``python -m odinseg``).

Each subcommand is one module of this package (``odinseg.cli.<command>``, dashes as
underscores) exposing ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``.
Those modules keep their top-level imports light (argparse only) so that ``odinseg --help``
stays fast; heavy imports happen inside ``run``. A module may set ``FAST_EXIT = True`` when its
``run`` leaves nothing behind when it returns (files written and closed, no child processes or
threads): run as a program, such a command then ends the process at once instead of through
the interpreter's teardown, which takes about 0.5 s of CPU once torch is imported.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from odinseg import __version__

# subcommand -> module implementing it
COMMANDS: dict[str, str] = {
    name: f"odinseg.cli.{name.replace('-', '_')}"
    for name in ("eval", "train", "synth", "segment", "demo", "convert-weights", "coco-export", "prepare",
                 "evaluate")
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="odinseg",
        description="ODIN: one model for 2D and 3D instance segmentation.",
    )
    parser.add_argument("--version", action="version", version=f"odinseg {__version__}")
    parser.add_argument(
        "--debug", action="store_true", help="show full tracebacks instead of one-line errors"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(module_name)
        command_parser = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(command_parser)
        command_parser.set_defaults(_run=module.run, _fast_exit=getattr(module, "FAST_EXIT", False))
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line ``argv`` (None: the process's own, ``sys.argv[1:]``); returns the
    exit status. With ``argv`` None a ``FAST_EXIT`` command ends the process itself after
    flushing stdout and stderr (callers passing a list, such as tests, always get a return)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    code = _run_command(args)
    if argv is None and args._fast_exit:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def _run_command(args: argparse.Namespace) -> int:
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print("odinseg: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError, KeyError, RuntimeError) as error:
        if args.debug:
            raise
        print(f"odinseg {args.command}: error: {_first_line(error)}", file=sys.stderr)
        return 2
    except Exception as error:  # a bug (or a library's own error type): still one line
        if args.debug:
            raise
        print(f"odinseg {args.command}: internal error: {type(error).__name__}: {_first_line(error)} "
              "(rerun with --debug for the traceback, and please report it)", file=sys.stderr)
        return 1


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__
