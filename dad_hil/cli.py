"""The ``dad-hil`` command line: one subcommand per module in :mod:`dad_hil.commands`.

Errors a user can cause (bad config, bad arguments, a bus that will not open, a broken log) are
subclasses of :class:`~dad_hil.errors.DadHilError`: they print one line, ``dad-hil: error: ...``,
and exit non-zero; ``--debug`` adds the traceback. Anything else is a bug in dad-hil: one line
``dad-hil: internal error: <Type>: <message> (...)`` without ``--debug``, the traceback with it.

Start-up is lazy (as cantools' ``_load_subparser``): only the chosen subcommand's module is
imported, so ``dad-hil --help`` and ``dad-hil --version`` import neither numba, matplotlib,
cantools nor python-can: this module imports only the standard library, the table of
subcommands (:mod:`dad_hil.commands`) and :mod:`dad_hil.errors` at the top.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import traceback
from collections.abc import Collection, Sequence
from typing import TYPE_CHECKING, Any, NoReturn

from dad_hil import __version__
from dad_hil.commands import COMMANDS, load_command
from dad_hil.commands._help import PlainHelpFormatter
from dad_hil.entry import EXIT_INTERRUPTED, EXIT_TERMINATED
from dad_hil.errors import DadHilError
from dad_hil.signals import Terminated

if TYPE_CHECKING:
    from sys import UnraisableHookArgs

__all__ = ["EXIT_ERROR", "EXIT_INTERRUPTED", "EXIT_TERMINATED", "EXIT_USAGE", "build_parser", "main"]

EXIT_ERROR = 1
EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (the full usage stays behind ``--help``)."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see --help)\n")


def build_parser(load: Collection[str] | None = None) -> argparse.ArgumentParser:
    """The ``dad-hil`` parser.

    Args:
        load: the subcommands whose modules are imported and whose real arguments are registered;
            ``None`` (the default) loads every one. Every other subcommand gets a placeholder that
            takes no arguments of its own but shows the same line in ``dad-hil --help``.
    """
    parser = _Parser(
        prog="dad-hil",
        description="Hardware-in-the-loop control of a Drive-Anti-Drive rig over CAN: the real-time"
        " controller, the emulated rig, the offline simulator and the log tools.",
        formatter_class=PlainHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"dad-hil {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(
        dest="command",
        metavar="COMMAND",
        parser_class=_Parser,
        title="commands (dad-hil COMMAND --help for each)",
    )
    sub.required = True
    for command in COMMANDS:
        if load is None or command.name in load:
            load_command(command.name).add_subparser(sub)
        else:
            # No -h of its own: "dad-hil SUB --help" must reach SUB's real parser (see _parse).
            sub.add_parser(command.name, help=command.help, add_help=False)
    return parser


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    """Parse ``argv``, importing only the subcommand it names.

    First pass: placeholders only, and unknown arguments tolerated, which is enough for argparse to
    find the subcommand (or to print the top-level help or version, or to refuse a missing or
    unknown subcommand, with the same messages as the full parser). Second pass: the full parser of
    that one subcommand, which does the real parsing and the subcommand's ``--help``.
    """
    first, _ = build_parser(load=()).parse_known_args(argv)
    return build_parser(load=(first.command,)).parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``dad-hil`` console script; returns the exit code."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args_list
    default_hook = sys.unraisablehook
    swallowed: list[BaseException] = []
    signalled, handlers_before = _note_signals()

    def unraisable(info: UnraisableHookArgs) -> None:
        # A Ctrl-C or SIGTERM that lands in a destructor (llvmlite's, while numba compiles) is
        # "ignored" by Python with a traceback on stderr, and the command would run on as if
        # never stopped. Deliver the signal again, from a timer thread a moment later: raised
        # here it would land in this hook and be ignored too. Its handler then runs in ordinary
        # code (it raises there, or a control loop's handler records it and the loop stops).
        exc = info.exc_value
        if isinstance(exc, KeyboardInterrupt | Terminated):
            swallowed.append(exc)
            sig = signal.SIGINT if isinstance(exc, KeyboardInterrupt) else signal.SIGTERM
            threading.Timer(0.01, os.kill, (os.getpid(), sig)).start()
        elif signalled and not debug:
            pass  # collateral of the interrupt (llvmlite's half-built objects): not the user's news
        else:
            default_hook(info)

    sys.unraisablehook = unraisable
    try:
        args = _parse(args_list)
        rc: int = args.func(args)
        if swallowed:  # the command ended before the signal came back: it was still asked to stop
            raise swallowed[0]
        return rc
    except (KeyboardInterrupt, Terminated) as exc:
        # A second Ctrl-C (or the group-wide SIGINT a terminal or `timeout` sends again) must
        # not turn the clean-up and this line into a traceback.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        if isinstance(exc, Terminated):
            print("dad-hil: terminated", file=sys.stderr)
            return EXIT_TERMINATED
        print("dad-hil: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        return EXIT_ERROR
    except DadHilError as exc:
        if debug:
            traceback.print_exc()
        print(f"dad-hil: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_ERROR
    except Exception as exc:
        # Not raised on purpose: a bug. Say so, rather than dressing it up as the user's mistake.
        if debug:
            traceback.print_exc()
            hint = "please report it"
        else:
            hint = "run with --debug for the traceback; please report it"
        print(f"dad-hil: internal error: {type(exc).__name__}: {_one_line(exc)} ({hint})", file=sys.stderr)
        return EXIT_ERROR
    finally:
        sys.unraisablehook = default_hook
        if not signalled:  # (after a signal both stay ignored: see the except clause above)
            for sig, before in handlers_before.items():
                signal.signal(sig, before)


def _note_signals() -> tuple[list[int], dict[signal.Signals, Any]]:
    """Keep SIGINT's and SIGTERM's behaviour (raise KeyboardInterrupt / Terminated) and note each
    in the returned list, so that what an interrupted compilation leaves behind can be told apart.
    Also returns the handlers it replaced (``main`` puts them back)."""
    got: list[int] = []
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def handler(signum: int, frame: Any) -> None:
        got.append(signum)
        before = previous[signal.Signals(signum)]
        if callable(before):
            before(signum, frame)  # Python's KeyboardInterrupt, or dad_hil.signals' Terminated
        raise KeyboardInterrupt if signum == signal.SIGINT else Terminated

    for s in previous:
        signal.signal(s, handler)
    return got, previous


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return " ".join(text.split())
