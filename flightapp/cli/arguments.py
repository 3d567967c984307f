"""argparse with the CLI's one-line error: bad arguments print one line and exit 2, no usage block."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn


class ArgumentParser(argparse.ArgumentParser):
    """An `argparse.ArgumentParser` whose errors are one line, pointing at --help for the usage.

    Subparsers made with `add_subparsers` are of this class too (argparse uses the parent's class).
    """

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


# Argument types: a value out of range is the parser's one-line error before any work starts, not an
# exception from deep inside a run (or, for an output file, after a 12-minute evaluation).
def int_in(low: int, high: int | None = None) -> Callable[[str], int]:
    """An argparse type: an integer in [low, high] (no upper bound if high is None)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < low or (high is not None and value > high):
            bound = f">= {low}" if high is None else f"in {low}..{high}"
            raise argparse.ArgumentTypeError(f"must be {bound}, got {value}")
        return value

    return parse


def float_above(low: float, inclusive: bool = False) -> Callable[[str], float]:
    """An argparse type: a finite number above ``low`` (or equal to it, if ``inclusive``)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not math.isfinite(value) or value < low or (value == low and not inclusive):
            raise argparse.ArgumentTypeError(f"must be a finite number {'>=' if inclusive else '>'} {low:g}, "
                                             f"got {text}")
        return value

    return parse


def output_file(text: str) -> str:
    """An argparse type: a file the command will write when it is done; its folder is made now, and one
    that cannot be written is refused now."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a folder, not a file")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise argparse.ArgumentTypeError(f"cannot make the folder of {text}: {e.strerror}") from None
    existed = path.exists()
    try:
        # opened as it will be written (os.access says yes to root on a read-only file system); appending
        # leaves an existing file as it is
        with path.open("a"):
            pass
    except OSError as e:
        raise argparse.ArgumentTypeError(f"{text} cannot be written: {e.strerror}") from None
    if not existed:
        path.unlink()
    return text
