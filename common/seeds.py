"""Seed lists on the command line: ``"1-30"``, ``"4,8,15"`` or a mix (``"1-3,7"``).

One parser for every tool that takes ``--seeds`` (benchmarks, the gallery, dataset
generation). Ranges are inclusive; seeds are non-negative; the order given is kept and a
repeated seed is taken once.
"""

from __future__ import annotations

import argparse


class SeedListError(argparse.ArgumentTypeError, ValueError):
    """A seed list that does not parse. Usable as an argparse ``type=`` error, and a ValueError."""


def parse_seeds(text: str) -> list[int]:
    """``"1-3,7"`` -> ``[1, 2, 3, 7]``; raises :class:`SeedListError` saying what was expected."""
    expected = "expected non-negative seeds and inclusive ranges like 1-30 or 4,8,15"
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        try:
            seeds = list(range(int(lo), int(hi) + 1)) if sep else [int(lo)]
        except ValueError:
            raise SeedListError(f"seeds: {expected}, got {part!r} in {text!r}") from None
        if not seeds:
            raise SeedListError(f"seeds: range {part!r} is empty ({expected})")
        if seeds[0] < 0:
            raise SeedListError(f"seeds: {part!r} is negative ({expected})")
        out += [s for s in seeds if s not in out]
    if not out:
        raise SeedListError(f"seeds: none given in {text!r} ({expected})")
    return out
