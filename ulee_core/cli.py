"""How every command line of the project fails: an expected failure (bad input, a missing, truncated or corrupt
file, a full disk, a refused configuration) is printed as one line `error: <what>: <why>` with exit status 2;
the traceback is kept for `--debug` (any position on the command line) or the environment variable ULEE_DEBUG=1.

    if __name__ == "__main__":
        sys.exit(cli.run(main))
"""

from __future__ import annotations

import argparse
import logging
import os
import sys


class UserError(Exception):
    """An expected failure a person can act on; its message names the file or field and the cause."""


class ArgumentParser(argparse.ArgumentParser):
    """argparse, failing like every other bad input: one `error: <what>: <why>` line and exit 2 (through `run`),
    not a usage block. `--help` still prints the usage."""

    def error(self, message: str):
        raise UserError(message)


# what a person can cause and mend; anything else is a bug and keeps its traceback. ValueError covers the
# configuration checks and JSON decoding, OSError every file-system failure, FloatingPointError a diverged run.
EXPECTED = (UserError, ValueError, OSError, FloatingPointError, KeyError)
DEBUG_FLAG = "--debug"


def describe(e: BaseException) -> str:
    """One line: an OSError as '<file>: <cause>', anything else as its message's first line."""
    if isinstance(e, OSError) and e.filename is not None and not isinstance(e, UserError):
        return f"{e.filename}: {e.strerror or e}"
    text = str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e)
    lines = [line for line in text.strip().splitlines() if line.strip()]
    return lines[0] if lines else type(e).__name__


def run(main, argv=None) -> int:
    """Call main(argv) (argv: sys.argv[1:] by default, without --debug); expected failures -> one line, exit 2."""
    entry_point = argv is None  # the process's own command line: it may leave at once (below)
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = DEBUG_FLAG in argv or os.environ.get("ULEE_DEBUG", "") not in ("", "0")
    argv = [a for a in argv if a != DEBUG_FLAG]
    if not debug:  # orbax logs a failed write from its own thread with a full traceback: the line below says it
        logging.getLogger("absl").setLevel(logging.CRITICAL)
    try:
        return main(argv) or 0
    except EXPECTED as e:
        if debug:
            raise
        print(f"error: {describe(e)}", file=sys.stderr)
        if entry_point:
            # leave at once: background threads of a failed checkpoint write (orbax's event loops) would print
            # pages of "Event loop is closed" at interpreter shutdown; every output is already written atomically
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(2)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


def devices_in(argv) -> int | None:
    """The value of `--devices N` / `--devices=N` on a command line, read before argparse runs (a command must
    ask for N virtual CPU devices before JAX starts); None when absent or not a number (argparse then says why)."""
    argv = list(argv)
    for i, a in enumerate(argv):
        value = argv[i + 1] if a == "--devices" and i + 1 < len(argv) else a.partition("=")[2]
        if a == "--devices" or a.startswith("--devices="):
            try:
                return int(value)
            except ValueError:
                return None
    return None
