"""Error types that name what was wrong: the file (and line), the value, the factor."""
from __future__ import annotations

import math

from pathlib import Path
from typing import Optional, Union


class SceneCodeError(Exception):
    """Base class of every error this project raises on purpose."""


class DataError(SceneCodeError, ValueError):
    """Bad input data; the message names the file and, for text files, the line."""

    def __init__(self, message: str, path: Optional[Union[str, Path]] = None,
                 line: Optional[int] = None):
        self.path = None if path is None else str(path)
        self.line = line
        where = ""
        if self.path is not None:
            where = self.path if line is None else f"{self.path}:{line}"
            where += ": "
        super().__init__(where + message)


class ModelError(SceneCodeError, ValueError):
    """A checkpoint or model configuration that cannot be used."""


class FactorError(SceneCodeError, ValueError):
    """Bad input to a factor; the message names the factor and its keys."""


class ConfigError(SceneCodeError, ValueError):
    """A configuration value out of its range; the message names the setting and the value."""


def check_config(owner: str, name: str, value, ok: bool, expected: str) -> None:
    """Raise ConfigError ``owner: name must be <expected>, got <value>`` unless ``ok``."""
    if not ok:
        raise ConfigError(f"{owner}: {name} must be {expected}, got {value!r}")


def int_at_least(minimum: int):
    """An argparse type: an integer >= ``minimum`` (argparse names the option on failure)."""
    import argparse

    def parse(text: str) -> int:
        value = int(text)
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value
    parse.__name__ = f"int>={minimum}"  # argparse's message: "invalid int>=1 value"
    return parse


class Terminated(KeyboardInterrupt):
    """SIGTERM (timeout, a job scheduler), raised where the process is, so that it unwinds as
    Ctrl-C does."""


def _terminate(signum, frame):
    raise Terminated


def finite_float(minimum: float = 0.0, inclusive: bool = True, maximum: float = math.inf):
    """An argparse type: a finite float >= ``minimum`` (> it where not ``inclusive``) and
    <= ``maximum``; argparse names the option on failure."""
    import argparse
    relation = ">=" if inclusive else ">"
    bound = f"{relation} {minimum:g}" + (f" and <= {maximum:g}" if maximum < math.inf else "")

    def parse(text: str) -> float:
        value = float(text)
        ok = (value >= minimum if inclusive else value > minimum) and value <= maximum
        if not (math.isfinite(value) and ok):
            raise argparse.ArgumentTypeError(f"must be a finite value {bound}, got {text}")
        return value
    parse.__name__ = f"float{relation}{minimum:g}" + (f"<={maximum:g}" if maximum < math.inf
                                                      else "")
    return parse


def show_defaults(parser):
    """Add ``(default: X)`` to the help of every option of ``parser`` that has a default and
    whose help does not already say it (argparse's ArgumentDefaultsHelpFormatter would repeat
    the defaults the helps name themselves, and skip the options without help). Returns the
    parser."""
    import argparse
    for action in parser._actions:
        default = action.default
        if not action.option_strings or any(default is v for v in (None, False,
                                                                     argparse.SUPPRESS)):
            continue
        if action.help == argparse.SUPPRESS or "default" in (action.help or ""):
            continue
        action.help = (action.help + " " if action.help else "") + "(default: %(default)s)"
    return parser


def run_cli(body, argv=None) -> int:
    """Run a CLI's body; a SceneCodeError reaches the user as ``error: ...`` on stderr and exit
    status 2 (a clear message naming the file or value, not a traceback), an OSError (a full
    disk, a folder removed under the run) as ``error: PATH: reason`` and exit status 1.

    Ctrl-C and SIGTERM unwind the body (its ``finally`` blocks and context managers run, so
    atomic writes stay whole and a recording is kept apart), print one line instead of a
    traceback, and then end the process by the same signal, as an uncaught interrupt would:
    a shell loop or a job scheduler sees a command stopped by SIGINT / SIGTERM, not one that
    exited. Under torchrun (WORLD_SIZE > 1) SIGTERM keeps its default: a rank blocked in a
    collective could not unwind, and the launcher stops the ranks itself."""
    import os
    import signal
    import sys
    import threading
    import warnings
    previous = None
    # UserWarnings (the commands' own, and any a library raises as one) read as one line,
    # like the errors, not as a source location and the line of code that warned; other
    # categories (RuntimeWarning, DeprecationWarning, ...) keep Python's format
    default_format = warnings.formatwarning
    warnings.formatwarning = _one_line_warning(default_format)
    if threading.current_thread() is threading.main_thread() and \
            int(os.environ.get("WORLD_SIZE", "1")) <= 1 and \
            signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        status = body(argv)
    except SceneCodeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # the machine, not the input: a full disk, a vanished folder
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as exc:
        signum = signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT
        print("interrupted: stopped before the end; every file written so far is complete "
              "(each is written atomically)", file=sys.stderr, flush=True)
        sys.stdout.flush()
        signal.signal(signum, signal.SIG_DFL)
        signal.raise_signal(signum)  # ends the process here, by that signal
        raise  # (only where the signal is blocked)
    finally:
        warnings.formatwarning = default_format
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return status if isinstance(status, int) else 0


def _one_line_warning(default_format):
    def format_warning(message, category, filename, lineno, line=None):
        if issubclass(category, UserWarning):
            return f"warning: {message}\n"
        return default_format(message, category, filename, lineno, line)
    return format_warning
