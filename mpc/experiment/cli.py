"""What the scripts share: thread limits, one-line errors and warnings."""
from __future__ import annotations

import argparse
import sys
import warnings

from tqdm import tqdm

from ..errors import ConfigError, EsnMpcError
from ..threads import LOOP_THREADS
from .config import cli_message, int_arg

#: BLAS and torch threads of the scripts by default (why one: :mod:`mpc.threads`).
DEFAULT_THREADS = LOOP_THREADS


def add_threads_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--threads", type=int_arg, default=DEFAULT_THREADS, metavar="N",
                        help=f"BLAS and torch threads (default: {DEFAULT_THREADS}; more helps only large "
                             "reservoirs' fits on an otherwise idle machine)")


def one_line_warnings(prog: str) -> None:
    """Show warnings as ``prog: warning: message`` lines on stderr, through ``tqdm.write`` so that a
    warning raised under a progress bar gets a line of its own instead of being drawn over."""
    def show(message, category, filename, lineno, file=None, line=None):
        tqdm.write(f"{prog}: warning: {message}", file=file or sys.stderr)
    warnings.showwarning = show


def cli_config_error(prog: str, err: EsnMpcError) -> int:
    """Report an error found before any work as one line (a setting named by its flag); exit code 2."""
    sys.stderr.write((cli_message(prog, err) if isinstance(err, ConfigError) else f"{prog}: error: {err}") + "\n")
    return 2


def run_main(prog: str, main, argv=None) -> int:
    """Run ``main(argv)``; an :class:`~mpc.EsnMpcError` ends it with one line and exit code 1, Ctrl-C
    with one line and exit code 130 (what a run had not finished is not written: results are written
    whole, at the end)."""
    one_line_warnings(prog)
    try:
        return main(argv)
    except EsnMpcError as err:                          # below any progress bar, not on its line
        tqdm.write(f"{prog}: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        tqdm.write(f"{prog}: interrupted", file=sys.stderr)
        return 130
