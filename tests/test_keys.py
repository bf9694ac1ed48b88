"""docs/KEYS.md and common/keys.py list the same keys; KeySpace builds valid, distinct keys."""

from __future__ import annotations

import inspect
import re
from pathlib import Path

import pytest
from pomona.common.keys import SERVICES, KeySpace, documented_key_templates
from pomona.common.messages import PixelClass

KEYS_MD = Path(__file__).resolve().parents[1] / "docs" / "KEYS.md"
# methods that take an argument, and how documented_key_templates() expands them
EXPANDED = {"perception_cloud": [c.name.lower() for c in PixelClass], "health": list(SERVICES)}
NOT_KEYS = {"robot_id", "prefix", "everything"}


def documented_in_tables() -> list[str]:
    keys = []
    for line in KEYS_MD.read_text(encoding="utf-8").splitlines():
        m = re.match(r"^\|\s*`(pomona/[^`]+)`\s*\|", line)
        if m:
            keys.append(m.group(1))
    return keys


def test_every_key_in_the_code_is_documented_and_vice_versa() -> None:
    code, doc = set(documented_key_templates()), documented_in_tables()
    assert len(doc) == len(set(doc)), f"KEYS.md lists a key twice: {sorted(k for k in doc if doc.count(k) > 1)}"
    missing, extra = sorted(code - set(doc)), sorted(set(doc) - code)
    assert not missing, f"keys built by common/keys.py but missing from docs/KEYS.md: {missing}"
    assert not extra, f"keys in docs/KEYS.md that common/keys.py does not build: {extra}"


def test_every_keyspace_member_is_covered_by_the_templates() -> None:
    """A new KeySpace method with arguments must be expanded in documented_key_templates()."""
    for name, member in inspect.getmembers(KeySpace):
        if name.startswith("_") or name in NOT_KEYS or isinstance(member, property):
            continue
        if callable(member):
            assert name in EXPANDED, f"KeySpace.{name}() is not expanded by documented_key_templates()"
    ks = KeySpace("ROBOT")
    templates = set(documented_key_templates())
    for name, args in EXPANDED.items():
        for a in args:
            assert getattr(ks, name)(a).replace("ROBOT", "<robot_id>") in templates


def test_keys_are_distinct_and_namespaced() -> None:
    keys = documented_key_templates()
    assert len(keys) == len(set(keys))
    a, b = KeySpace("r1"), KeySpace("r2")
    assert a.camera_frame == "pomona/r1/camera/frame" != b.camera_frame
    assert a.sim_render.startswith("pomona/r1/@sim/")
    assert all(k.startswith("pomona/<robot_id>/") for k in keys)


@pytest.mark.parametrize("bad", ["", "a/b", "*", "x" * 65, "@sim", "r 1"])
def test_bad_robot_ids_and_services_are_refused(bad: str) -> None:
    with pytest.raises(ValueError, match="robot_id"):
        KeySpace(bad)
    with pytest.raises(ValueError, match="service"):
        KeySpace("ok").health(bad)
