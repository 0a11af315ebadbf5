import pytest
from hypothesis import given
from hypothesis import strategies as st

from linesam.config import parse_seeds
from linesam.errors import ConfigError


@given(st.lists(st.tuples(st.integers(0, 500), st.integers(0, 30)), min_size=1, max_size=6))
def test_parse_seeds_ranges(parts):
    text = ",".join(f"{a}-{a + n}" if n else str(a) for a, n in parts)
    expected = sorted({s for a, n in parts for s in range(a, a + n + 1)})
    assert parse_seeds(text) == expected


@pytest.mark.parametrize("bad", ["", "a", "3-1", "-2", "1-2-3", "1,,2", "0-x"])
def test_parse_seeds_rejects(bad):
    with pytest.raises(ConfigError, match="--seeds"):
        parse_seeds(bad)


@pytest.mark.parametrize("bad", ["0-", "-", "5-,1", "+3", "1_0", "٣", "0x3", "1.5", "4294967296"])
def test_parse_seeds_rejects_open_ranges_and_odd_numbers(bad):
    with pytest.raises(ConfigError, match="--seeds"):
        parse_seeds(bad)


def test_parse_seeds_counts_before_building_the_list():
    import time

    from linesam.config import MAX_SEEDS

    t = time.perf_counter()
    with pytest.raises(ConfigError, match=r"names 100000001 seeds; at most 100000"):
        parse_seeds("0-100000000")
    with pytest.raises(ConfigError, match=r"names 4294967296 seeds"):
        parse_seeds("0-4294967295")
    assert time.perf_counter() - t < 0.5  # no list of 10^8 seeds was built
    with pytest.raises(ConfigError, match=rf"names {MAX_SEEDS + 1} seeds"):
        parse_seeds(f"0-{MAX_SEEDS - 1},{MAX_SEEDS}")
    # overlapping ranges are counted once
    assert len(parse_seeds(f"0-{MAX_SEEDS - 1},5-{MAX_SEEDS - 1},7")) == MAX_SEEDS
    assert parse_seeds(" 2 - 4 , 1") == [1, 2, 3, 4]
