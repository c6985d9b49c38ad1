"""The compiled standard normals are NumPy's, number for number, and leave the same state."""

from __future__ import annotations

import numpy as np
import pytest

from sim.engines import normals
from sim.model.randomness import TRIAL_BLOCK, BlockNormals, Stream, generator


def test_the_compiled_path_is_the_one_that_runs_here():
    """Else every other test here would compare NumPy with itself."""
    assert normals.COMPILED


def _pair(seed: int, bit_generator=np.random.PCG64):
    return (np.random.Generator(bit_generator(seed)), np.random.Generator(bit_generator(seed)))


@pytest.mark.parametrize("seed", [0, 1, 7, 12345, 2**32 + 1, 2**64 - 1])
@pytest.mark.parametrize("size", [0, 1, 2, 255, 4096, 300_000])
def test_the_numbers_and_the_state_after_them_are_numpys(seed, size):
    ours, numpy_rng = _pair(seed)
    ours.uniform(size=3)  # a stream that has drawn something else first, as a block's has
    numpy_rng.uniform(size=3)
    got = np.empty(size)
    normals.fill_standard_normal(ours, got)
    assert np.array_equal(got, numpy_rng.standard_normal(size))
    assert ours.bit_generator.state == numpy_rng.bit_generator.state
    assert np.array_equal(ours.standard_normal(5), numpy_rng.standard_normal(5))


def test_the_ziggurats_rare_paths_are_numpys():
    """About 0.7% of the numbers leave the fast path (the wedges, and the tail beyond
    r = 3.65 through two logarithms): 4 million numbers take both tens of thousands of
    times, and the extremes come out equal too."""
    ours, numpy_rng = _pair(20260719)
    got = np.empty(4_000_000)
    normals.fill_standard_normal(ours, got)
    expected = numpy_rng.standard_normal(got.size)
    assert np.array_equal(got, expected)
    assert np.abs(got).max() > 4.5  # the tail was reached


def test_a_block_drawn_compiled_then_by_numpy_is_one_stream():
    """A block's normals may be drawn by both (the NumPy path redoes undecided trials): in
    any mix of calls they are the stream's numbers in order."""
    compiled = BlockNormals(generator(20260719, Stream.TRIALS, 3))
    plain = BlockNormals(generator(20260719, Stream.TRIALS, 3))
    compiled.upto(5, normals.fill_standard_normal)
    compiled.upto(9)
    compiled.upto(40, normals.fill_standard_normal)
    z = compiled.upto(41)
    assert z.shape[1:] == (2, TRIAL_BLOCK)
    assert np.array_equal(z[:41], plain.upto(41)[:41])


@pytest.mark.parametrize("bit_generator", [np.random.SFC64, np.random.Philox, np.random.MT19937])
def test_another_bit_generator_draws_with_numpy(bit_generator):
    ours, numpy_rng = _pair(11, bit_generator)
    got = np.empty(1000)
    normals.fill_standard_normal(ours, got)
    assert np.array_equal(got, numpy_rng.standard_normal(1000))


def test_a_non_contiguous_target_is_refused_as_numpy_refuses_it():
    ours, numpy_rng = _pair(3)
    buffer = np.zeros((100, 2))
    with pytest.raises(ValueError):
        numpy_rng.standard_normal(out=buffer[:, 0])
    with pytest.raises(ValueError):
        normals.fill_standard_normal(ours, buffer[:, 0])
    assert not buffer.any()


def test_the_self_check_fails_when_one_number_differs(monkeypatch):
    real = normals._compiled_fill

    def off_by_one_ulp(state, out):
        real(state, out)
        out[1000] = np.nextafter(out[1000], np.inf)

    assert normals._self_check()
    monkeypatch.setattr(normals, "_compiled_fill", off_by_one_ulp)
    assert not normals._self_check()


def test_a_float32_target_is_refused_as_numpy_refuses_it():
    ours, numpy_rng = _pair(8)
    with pytest.raises(TypeError):
        numpy_rng.standard_normal(out=np.empty(10, dtype=np.float32))
    with pytest.raises(TypeError):
        normals.fill_standard_normal(ours, np.empty(10, dtype=np.float32))
