"""The two-namespace harness for the tests (the code lives in ``pomona.bench._netns`` so that
``pomona bench crosshost`` uses the same one)."""

from __future__ import annotations

import pytest
from pomona.bench._netns import GPU_SERVICES, NetnsUnavailable, TwoHosts, check_available, netns_stack

__all__ = ["GPU_SERVICES", "TwoHosts", "netns_stack", "require_netns"]


def require_netns() -> None:
    """Skip the calling test, saying why, when root or ``ip netns`` is missing."""
    try:
        check_available()
    except NetnsUnavailable as exc:
        pytest.skip(str(exc))
