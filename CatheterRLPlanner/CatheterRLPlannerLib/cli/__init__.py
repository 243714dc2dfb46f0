"""Command line: ``catheter-rl-planner <command> ...``, one module per command.

Bad input prints one line, ``error: <what is wrong and what to do>``, and exits with code 2. The
modules import only argparse and the library's light foundations at their top, so ``--help`` is
quick; a command imports what it plans with when it runs.
"""

from __future__ import annotations

import re
import sys
from typing import Callable, Sequence

from .. import __version__
from ..errors import PlannerInputError, TrainingFailedError
from . import access, cohort, demo, evaluate, grid, info, plan, train
from .common import EXIT_BAD_INPUT, Parser

COMMANDS: list[Callable] = [grid.add_parser, cohort.add_parser, info.add_parser, plan.add_parser, access.add_parser,
                            train.add_parser, evaluate.add_parser, demo.add_parser]


def build_parser():
    parser = Parser(prog="catheter-rl-planner",
                    description="Steerable-catheter path planning for keyhole neurosurgery (GA3C, A*, RRT*).")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for add in COMMANDS:
        add(sub)
    return parser


POINT_FLAGS = ("--entry", "--target", "--entry-zone")


def _attach_negative_points(argv: list[str]) -> list[str]:
    """Let '--entry -12.5,3,4' through: argparse would take '-12.5,3,4' for an option."""
    joined: list[str] = []
    index = 0
    while index < len(argv):
        token = argv[index]
        if token in POINT_FLAGS and index + 1 < len(argv) and re.match(r"^-[\d.]", argv[index + 1]):
            joined.append(f"{token}={argv[index + 1]}")
            index += 2
            continue
        joined.append(token)
        index += 1
    return joined


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(_attach_negative_points(list(sys.argv[1:] if argv is None else argv)))
    try:
        if args.command in ("plan", "access", "evaluate", "demo"):
            from ..threads import apply_thread_policy
            apply_thread_policy()
        return int(args.func(args) or 0)
    except PlannerInputError as error:
        print(f"catheter-rl-planner {args.command}: error: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as error:  # an unwritable output folder, a full disk: the user's to fix
        print(f"catheter-rl-planner {args.command}: error: {error.strerror or error}: "
              f"{error.filename or ''}".rstrip(": "), file=sys.stderr)
        return EXIT_BAD_INPUT
    except TrainingFailedError as error:
        print(f"catheter-rl-planner {args.command}: error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"catheter-rl-planner {args.command}: interrupted", file=sys.stderr)
        return 130


__all__ = ["build_parser", "main"]
