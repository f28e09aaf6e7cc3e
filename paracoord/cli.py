"""The ``paracoord`` command line: every subcommand, one parser.

Each module of :data:`COMMAND_MODULES` adds top-level subcommands with
``register(subparsers)``; each module of :data:`BENCH_MODULES` adds a benchmark
under ``paracoord bench`` with ``register_bench(subparsers)``. Errors are reported
as one clear line (or a JSON object with ``--json``) and a non-zero exit code,
never a traceback; set ``PARACOORD_DEBUG=1`` to see tracebacks of internal errors.

The launcher starts its child processes as ``python -m paracoord.cli ...``.
"""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import importlib
import os
import signal
import sys
from collections.abc import Sequence

from paracoord.cli_args import EXIT_BROKEN_PIPE, EXIT_FAILED, EXIT_USAGE, report_error
from protocol.validation import ProblemError

#: Modules adding top-level subcommands, in the order ``paracoord --help`` lists them.
COMMAND_MODULES = (
    "paracoord.commands.solve",
    "paracoord.commands.service",
    "paracoord.commands.nodes",
    "paracoord.commands.hier",
    "paracoord.commands.uav",
    "paracoord.commands.water",
    "paracoord.commands.security",
    "paracoord.commands.chaos",
    "paracoord.demo",
)

#: Modules adding ``paracoord bench`` targets.
BENCH_MODULES = (
    "paracoord.bench.random_qp",
    "paracoord.bench.bus",
    "paracoord.bench.water",
    "paracoord.bench.uav",
)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="paracoord",
        description="Distributed QP / MPC solving by parametric coordination.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    bench = sub.add_parser("bench", help="benchmarks (comparison tables)")
    bench_sub = bench.add_subparsers(dest="target", metavar="TARGET")
    for name in BENCH_MODULES:
        importlib.import_module(name).register_bench(bench_sub)
    parser.set_defaults(func=None, _parser=parser, _bench=bench)
    return parser


def _install_signal_handlers() -> None:
    """SIGINT stops every command; SIGUSR1 prints every thread's stack to stderr."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        # A background job of a non-interactive shell starts with SIGINT ignored (and
        # would then ignore `kill -INT`); every paracoord command stops on SIGINT.
        with contextlib.suppress(ValueError):  # not the main thread: leave it
            signal.signal(signal.SIGINT, signal.default_int_handler)
    if hasattr(signal, "SIGUSR1"):
        # `kill -USR1 <pid>`: how a stuck process (router, coordinator, agent,
        # launcher) tells where it is stuck. Not when stderr is no file (in-process use).
        with contextlib.suppress(OSError, ValueError, AttributeError):
            faulthandler.register(signal.SIGUSR1, all_threads=True)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``paracoord`` console script."""
    _install_signal_handlers()
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.func is None:
        (args._bench if args.command == "bench" else parser).print_help()
        return EXIT_USAGE
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        print("paracoord: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader of our output went away (`paracoord ... | head`): not a failure of
        # the command. Python would report the same error again when it flushes stdout at
        # exit, so stdout goes to /dev/null; 141 is what a shell shows for SIGPIPE.
        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
    except ProblemError as err:
        return report_error(args, str(err), EXIT_USAGE)
    except Exception as err:  # last resort: one line, not a traceback
        if os.environ.get("PARACOORD_DEBUG"):
            raise
        return report_error(args, f"internal error: {type(err).__name__}: {err}", EXIT_FAILED)


if __name__ == "__main__":
    sys.exit(main())
