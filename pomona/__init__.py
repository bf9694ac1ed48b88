"""Pomona: an open-source stack for autonomous fruit-harvesting robot arms.

The distribution maps the top-level folders ``common/``, ``services/``, ``sim/`` and
``bench/`` to ``pomona.common``, ``pomona.services``, ``pomona.sim`` and ``pomona.bench``.
Importing this package has no side effects.
"""

__version__ = "0.1.0"
