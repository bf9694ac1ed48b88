"""``pomona bench <name> [args]``: runs ``pomona.bench.<name>.main(argv)`` (the file ``bench/<name>.py``).

Benchmarks: codec, camera, perception, planner, harvest, ik, ... (every module of this
package except ``cli`` and private ones). ``pomona bench <name> --help`` shows its options.
"""

from __future__ import annotations

import importlib
import pkgutil
import re
import sys

import pomona.bench as _pkg

_NAME_RE = re.compile(r"^[a-z][a-z0-9_]*$")


def available() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules(_pkg.__path__)
                  if m.name != "cli" and not m.name.startswith("_"))


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    names = available()
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: pomona bench <name> [args]\n\nbenchmarks: " + ", ".join(names))
        return 0
    name, rest = argv[0], argv[1:]
    if not _NAME_RE.match(name) or name not in names:
        print(f"pomona bench: unknown benchmark {name!r}; expected one of: {', '.join(names)}", file=sys.stderr)
        return 2
    module_name = f"pomona.bench.{name}"
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name == module_name:
            print(f"pomona bench: benchmark module {module_name} is missing", file=sys.stderr)
        else:
            print(f"pomona bench {name}: needs the Python module {exc.name!r}, which is not installed "
                  "(see pyproject.toml's extras)", file=sys.stderr)
        return 2
    main_fn = getattr(module, "main", None)
    if not callable(main_fn):
        print(f"pomona bench: {module_name} has no main(argv) function", file=sys.stderr)
        return 2
    return int(main_fn(rest) or 0)
