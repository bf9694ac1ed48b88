"""Every registered schema round-trips exactly through the codec (property tests).

The strategies are built from each schema's type hints (tests/msgfactory.py), so a new
schema is covered as soon as it is registered; one that cannot be generated fails here.
"""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from msgfactory import diff, message_strategy, seeded_message
from pomona.common import messages  # noqa: F401  (registers every schema)
from pomona.common.codec import SCHEMAS, decode, encode

ALL = sorted(SCHEMAS)
EXAMPLES = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def test_the_schema_registry_is_populated() -> None:
    assert len(ALL) >= 40, ALL
    for name, cls in SCHEMAS.items():
        assert name == cls.SCHEMA


@pytest.mark.parametrize("schema", ALL)
def test_every_schema_can_be_generated(schema: str) -> None:
    # deterministic generator too (the two-process test relies on it)
    a, b = seeded_message(schema, 7), seeded_message(schema, 7)
    assert type(a) is SCHEMAS[schema]
    assert diff(a, b) == []


@pytest.mark.parametrize("schema", ALL)
def test_round_trip_exact(schema: str) -> None:
    @EXAMPLES
    @given(message_strategy(SCHEMAS[schema]))
    def check(msg):
        back = decode(encode(msg), type(msg))
        assert diff(msg, back) == []
        assert back == msg

    check()


@pytest.mark.parametrize("schema", ALL)
def test_round_trip_with_image_compression(schema: str) -> None:
    """PNG depth (and every other field) exact; JPEG colour only keeps dtype and shape here
    (its accuracy is tested on natural-looking images in test_codec.py)."""

    @EXAMPLES
    @given(message_strategy(SCHEMAS[schema]))
    def check(msg):
        back = decode(encode(msg, compress_images=True), type(msg))
        assert diff(msg, back, jpeg_tol=255.0) == []

    check()


@settings(max_examples=40, deadline=None)
@given(st.data())
def test_encoding_is_deterministic(data: st.DataObject) -> None:
    schema = data.draw(st.sampled_from(ALL))
    msg = data.draw(message_strategy(SCHEMAS[schema]))
    assert encode(msg) == encode(decode(encode(msg), type(msg)))


def test_a_schema_the_builder_cannot_satisfy_fails_loudly() -> None:
    """Unregistered stand-ins (registering would leak into the registry): an unsupported
    field type, and an invariant without a targeted rule, both raise CannotGenerateError."""
    import dataclasses

    import numpy as np
    from msgfactory import Builder, CannotGenerateError, RngDrawer
    from pomona.common.codec import Message

    @dataclasses.dataclass(eq=False)
    class Odd(Message):
        SCHEMA = "OddForTest"
        tags: set[int]

    @dataclasses.dataclass(eq=False)
    class Picky(Message):
        SCHEMA = "PickyForTest"
        name: str

        def __post_init__(self) -> None:
            if self.name != "exactly this":
                raise ValueError("name must be 'exactly this'")

    for cls in (Odd, Picky):
        with pytest.raises(CannotGenerateError, match=cls.SCHEMA):
            Builder().message(cls, RngDrawer(np.random.default_rng(0)))
