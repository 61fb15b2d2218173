"""The ``tpm`` command line: one module per command, each registering its parser and handler.

All physical options are in SI units (m, s, Pa, Hz, rad/m). Exit status 0 on success, 2 on bad
input or usage with a one-line ``error: ...`` on stderr (``--debug`` shows the traceback), 3 when a
fit ran but did not converge (its result is still printed), 4 when ``--batch`` fitted some files
and not others. Warnings from the library reach stderr as one ``warning: ...`` line each
(``--quiet`` silences them).
"""

from __future__ import annotations

import argparse
import sys
import warnings
from collections.abc import Sequence

from . import demo, fit, generate, landscape, moduli, plot, predict, simulate, track
from . import map as map_cmd
from .common import EXIT_BAD_INPUT, CLIError, _one_line, _Parser, check_outputs

__all__ = ["main", "build_parser", "check_outputs", "CLIError"]

#: the commands in the order of ``tpm --help``
COMMAND_MODULES = (fit, simulate, landscape, plot, demo, moduli, track, predict, generate, map_cmd)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="tpm", description="Twin-peak method for shear wave viscoelasticity.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    parser.add_argument("--quiet", action="store_true", help="do not print warnings")
    parser.add_argument("--force", action="store_true", help="replace output files that exist")
    # the same two flags after the command name (SUPPRESS keeps the top-level value otherwise)
    common = _Parser(add_help=False)
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks")
    common.add_argument("--quiet", action="store_true", default=argparse.SUPPRESS, help="do not print warnings")
    common.add_argument("--force", action="store_true", default=argparse.SUPPRESS, help="replace outputs that exist")
    sub = parser.add_subparsers(dest="command", required=True)
    for module in COMMAND_MODULES:
        module.register(sub, common)
    return parser


def _warning_printer(seen: set[str]):
    """``warnings.showwarning`` replacement: one ``warning: ...`` line on stderr per distinct message."""

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        text = " ".join(str(message).split())
        if text in seen:
            return
        seen.add(text)
        print(f"warning: {text}", file=sys.stderr)

    return show


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the command is, so that it stops as on Ctrl-C (workers stopped,
    temporary files removed, a generation left resumable)."""


def _terminate_as_interrupt() -> None:
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return

    def handler(signum, frame):
        raise Terminated()

    signal.signal(signal.SIGTERM, handler)


def main(argv: Sequence[str] | None = None) -> int:
    from ..memory import retain_unless_disabled

    parser = build_parser()
    args = parser.parse_args(argv)
    # batched simulations and fits reuse freed memory instead of faulting in fresh pages
    # (TPM_TORCH_RETAIN_MEMORY=0 keeps the allocator's defaults; forked workers inherit it)
    retain_unless_disabled()
    handler = args.handler
    _terminate_as_interrupt()
    try:
        with warnings.catch_warnings():
            if args.quiet:
                warnings.simplefilter("ignore")
            else:
                warnings.simplefilter("always", UserWarning)
                warnings.simplefilter("always", RuntimeWarning)
                warnings.showwarning = _warning_printer(set())
            return int(handler(args) or 0)
    except MemoryError as exc:
        if args.debug:
            raise
        print(f"error: out of memory ({_one_line(exc)}): the input or a size option is too large", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (CLIError, ValueError, TypeError, KeyError, OSError, RuntimeError) as exc:
        if args.debug:
            raise
        print(f"error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except Terminated:
        print("error: terminated (SIGTERM)", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a defect, not bad input: still one line, never a traceback
        if args.debug:
            raise
        msg = " ".join(str(exc).split())
        print(
            f"error: internal error ({type(exc).__name__}: {msg}); rerun with --debug for the traceback",
            file=sys.stderr,
        )
        return 1
