"""Every decoder of outside input under a seeded property-based fuzzer (hypothesis): random bytes
and mutations of valid inputs raise nothing but the decoder's documented error, and never hang.
The long run (>= 1 M inputs per decoder, coverage-guided) is bench/fuzz_bench.py."""

import pytest
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from tests.fuzz.targets import TARGETS, seeds

SEEDS = seeds()


@st.composite
def mutated(draw, name: str):
    """A valid input of the target with a few bytes flipped, cut, or inserted; or random bytes."""
    pool = SEEDS[name]
    if not pool or draw(st.integers(0, 4)) == 0:
        return draw(st.binary(max_size=2048))
    data = bytearray(draw(st.sampled_from(pool)))
    for _ in range(draw(st.integers(1, 6))):
        op = draw(st.integers(0, 3))
        i = draw(st.integers(0, max(0, len(data) - 1)))
        if op == 0 and data:
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == 1:
            del data[i:i + draw(st.integers(1, 16))]
        elif op == 2:
            data[i:i] = draw(st.binary(min_size=1, max_size=16))
        elif data:
            data[i] = draw(st.sampled_from([0x00, 0xFF, 0x7F, 0x80, 0xC0, 0xC1, 0xCB, 0xDC, 0xDE, ord("["), ord("{")]))
    return bytes(data)


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_decoder_raises_only_its_documented_error(name):
    target = TARGETS[name]

    @seed(20261214)
    @settings(max_examples=150 if name in ("mcap", "fish_model", "surrogate_model") else 300, deadline=2000,
              database=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(mutated(name))
    def run(data):
        target(data)

    run()


def test_the_seeds_are_valid_inputs():
    """The mutations start from inputs each decoder accepts (else the fuzzing tests only the front door)."""
    from koi.proto import decode

    for name, pool in SEEDS.items():
        assert pool, name
        if name.startswith("decode_"):
            for data in pool:
                decode(name[len("decode_"):], data)
