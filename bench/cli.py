"""``pomona bench <name> ...``: runs ``bench/<name>.py:main(argv)``."""

from __future__ import annotations

import importlib
import pkgutil
import sys

import pomona.bench as _pkg


def available() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules(_pkg.__path__) if m.name not in ("cli",) and not m.name.startswith("_"))


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    names = available()
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: pomona bench <name> [args]\n\nbenchmarks: " + ", ".join(names))
        return 0
    name, rest = argv[0], argv[1:]
    if name not in names:
        print(f"unknown benchmark {name!r}; expected one of: {', '.join(names)}", file=sys.stderr)
        return 2
    return int(importlib.import_module(f"pomona.bench.{name}").main(rest) or 0)
