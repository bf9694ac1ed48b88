"""The one ``--seeds`` parser shared by the benchmarks, the gallery and dataset generation."""

from __future__ import annotations

import argparse

import pytest
from pomona.common.seeds import SeedListError, parse_seeds


@pytest.mark.parametrize("text,expected", [("1-5", [1, 2, 3, 4, 5]), ("4,8,15", [4, 8, 15]),
                                           ("1-3,2,7", [1, 2, 3, 7]), (" 30 ", [30]), ("0", [0])])
def test_parses_ranges_and_lists_in_order_without_repeats(text, expected):
    assert parse_seeds(text) == expected


@pytest.mark.parametrize("text", ["", ",", "a-b", "5-1", "x", "-3", "1-", "1.5"])
def test_refuses_nonsense_saying_what_was_expected(text):
    with pytest.raises(SeedListError, match="seeds") as info:
        parse_seeds(text)
    assert isinstance(info.value, ValueError)


def test_works_as_an_argparse_type():
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=parse_seeds)
    assert parser.parse_args(["--seeds", "2-4"]).seeds == [2, 3, 4]
    with pytest.raises(SystemExit):
        parser.parse_args(["--seeds", "4-2"])
