"""Argument parsing shared by the CLIs: one-line errors (exit 2) and the range and width types."""

from __future__ import annotations

import argparse


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line and exit 2, like every other bad input
        self.exit(2, f"{self.prog}: error: {message}\n")


def pair(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in text.replace(",", " ").split())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two numbers 'LOW,HIGH', got {text!r}") from None
    return lo, hi


def widths(text: str) -> tuple[int, ...]:
    try:
        widths = tuple(int(x) for x in text.replace(",", " ").split())
    except ValueError:
        widths = ()
    if not widths:
        raise argparse.ArgumentTypeError(f"expected integers like '20' or '32,32', got {text!r}")
    return widths


