"""What the bundle's commands share on the command line: one-line errors that name the option
and the bad item, typed options, and the exit codes.

Standard library only, so that ``onboard`` can use it as well as ``sim`` and ``offline``.
"""
from __future__ import annotations

import argparse
import math
import re
import textwrap
from collections.abc import Callable, Iterable, Sequence

__all__ = ["EXIT_OK", "EXIT_BAD_INPUT", "EXIT_FAULT", "EXIT_INTERRUPTED", "EXIT_CODES_HELP", "Parser",
           "number_list", "whole", "positive_number", "attach_negative_lists"]

EXIT_OK, EXIT_BAD_INPUT, EXIT_FAULT, EXIT_INTERRUPTED = 0, 2, 3, 130
EXIT_CODES_HELP = ("exit codes: 0 done, 2 bad input (an option or a file; the message names it), "
                   "3 device or run fault, 130 stopped by Ctrl-C (what was written so far stays readable)")


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line (``PROG: error: MESSAGE; see PROG --help``,
    exit 2) and whose help ends with the exit codes (``exit_codes=False`` leaves them out).
    Sub-commands made with ``add_subparsers().add_parser`` are Parsers too."""

    def __init__(self, *args, exit_codes: bool = True, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.exit_codes = exit_codes

    def error(self, message: str):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}; see {self.prog} --help\n")

    def format_help(self) -> str:
        text = super().format_help()
        return f"{text}\n{textwrap.fill(EXIT_CODES_HELP, 100)}\n" if self.exit_codes else text


def number_list(kind: type = float, *, minimum: float | None = None) -> Callable[[str], list]:
    """An argparse type for a comma-separated list of ``kind`` (float or int); a bad item is named.

    Floats must be finite; ``minimum`` is an inclusive lower bound for every item."""
    noun = "a whole number" if kind is int else "a finite number"

    def parse(text: str) -> list:
        values = []
        for item in text.split(","):
            try:
                value = kind(item)
            except ValueError:
                raise argparse.ArgumentTypeError(f"{item.strip()!r} is not {noun} (in {text!r})") from None
            if not math.isfinite(value):
                raise argparse.ArgumentTypeError(f"{item.strip()!r} is not {noun} (in {text!r})")
            if minimum is not None and value < minimum:
                raise argparse.ArgumentTypeError(f"{item.strip()!r} is below {minimum:g} (in {text!r})")
            values.append(value)
        return values

    parse.__name__ = f"{kind.__name__}_list"
    return parse


def whole(minimum: int = 1) -> Callable[[str], int]:
    """An argparse type for a whole number of at least ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {value}")
        return value

    parse.__name__ = "whole number"
    return parse


def positive_number(text: str) -> float:
    """An argparse type for a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


_NEGATIVE_LIST = re.compile(r"^-[\d.][^=]*$")


def attach_negative_lists(argv: Sequence[str], options: Iterable[str]) -> list[str]:
    """Join ``--low -1.57,0.2`` into ``--low=-1.57,0.2`` for the list ``options``.

    argparse reads a value that starts with '-' and is not one plain number as the next
    option, so a list of bounds that starts negative would need ``=``; this accepts both."""
    wanted, out, i = set(options), [], 0
    while i < len(argv):
        if argv[i] in wanted and i + 1 < len(argv) and _NEGATIVE_LIST.match(argv[i + 1]):
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out
