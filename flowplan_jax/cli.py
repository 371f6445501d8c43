"""One way for every command line to fail: a user error is one `error: ...` line, exit 2.

The command lines `python -m flowplan_jax.data`, `flowplan_jax.plan`,
`experiments.run|evaluate|closed_loop` and `benchmarks.costs|latency|samples_per_budget`
wrap their `main(argv)` with `main_guard`:

- a user error (a bad path or argument, a malformed data file, a missing or damaged model:
  `ValueError` and its subclasses such as `CommonRoadError`, `SceneError`,
  `ModelFileError`; `FileNotFoundError`, `NotADirectoryError`, `IsADirectoryError`,
  `PermissionError`) prints `error: MESSAGE` to stderr and returns 2;
- Ctrl-C prints `interrupted` and returns 130 (finished work is on disk: training
  checkpoints, evaluation sections);
- anything else is a genuine bug and keeps its traceback;
- `--debug` (or `FLOWPLAN_DEBUG=1`) re-raises user errors too, with their traceback.

Argument-syntax errors stay argparse's own (usage line + `PROG: error: ...`, exit 2).

`add_debug_flag(parser)` documents `--debug` in a parser's `--help`; `warn(message)` is
the one-line `warning: ...` that loaders print for a file they skip.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
from collections.abc import Callable, Sequence

__all__ = ["USER_ERRORS", "add_debug_flag", "main_guard", "warn"]

USER_ERRORS: tuple[type[BaseException], ...] = (
    ValueError,
    FileNotFoundError,
    NotADirectoryError,
    IsADirectoryError,
    PermissionError,
)
DEBUG_FLAG = "--debug"
DEBUG_ENV = "FLOWPLAN_DEBUG"


def warn(message: str) -> None:
    """Print one `warning: MESSAGE` line to stderr (a skipped file, a rebuilt cache), on a
    line of its own above any tqdm progress bar."""
    line = f"warning: {' '.join(message.split())}"
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency
        print(line, file=sys.stderr, flush=True)
        return
    tqdm.write(line, file=sys.stderr)
    sys.stderr.flush()


def add_debug_flag(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add `--debug` (show the traceback of a user error) to `parser`; returns it."""
    parser.add_argument(DEBUG_FLAG, action="store_true", default=argparse.SUPPRESS,
                        help="show the full traceback of an error")
    return parser


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    if isinstance(err, OSError) and err.filename is not None and str(err.filename) not in text:
        text = f"{err.filename}: {text}"
    return text or type(err).__name__


def main_guard(main: Callable[..., int | None]) -> Callable[..., int]:
    """Wrap `main(argv=None) -> exit code` as described in the module docstring."""

    @functools.wraps(main)
    def guarded(argv: Sequence[str] | None = None, *args, **kwargs) -> int:
        given = list(sys.argv[1:] if argv is None else argv)
        debug = DEBUG_FLAG in given or os.environ.get(DEBUG_ENV, "") not in ("", "0")
        try:
            code = main(argv, *args, **kwargs)
        except USER_ERRORS as err:
            if debug:
                raise
            print(f"error: {_one_line(err)}", file=sys.stderr, flush=True)
            return 2
        except KeyboardInterrupt:
            if debug:
                raise
            print("interrupted", file=sys.stderr, flush=True)
            return 130
        return 0 if code is None else int(code)

    return guarded
