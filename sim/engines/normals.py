"""NumPy's standard normals, compiled: the same numbers from the same PCG64 state.

`fill_standard_normal(rng, out)` gives exactly what `rng.standard_normal(out=out)` gives
and leaves `rng` where that call would leave it, so the randomness contract
(`sim.model.randomness`) is untouched by which of the two draws a block's normals. It runs
NumPy's own algorithms, written out with numba: the PCG64 generator (128-bit LCG, XSL-RR
output) and the 256-layer ziggurat of `random_standard_normal`, with NumPy's tables as numba
ships them. Inlined, they draw about 2.5 times as fast as NumPy, which calls the generator
through a function pointer for every number; in the closed loop the draw is most of a
single condition's time.

At import, a self-check draws from fixed seeds both ways, through the ziggurat's rare paths
too; if any number differs (another NumPy or numba version, say), `COMPILED` is False and
every fill is NumPy's own. A Generator on another bit generator is always NumPy's own.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from sim.engines.kernel import compile_cached

try:  # NumPy's ziggurat tables, as numba's own Generator support uses them
    from numba.np.random._constants import (
        fi_double,
        ki_double,
        wi_double,
        ziggurat_nor_inv_r,
        ziggurat_nor_r,
    )
except ImportError:  # pragma: no cover - a numba without them: NumPy draws
    ki_double = None

_U = np.uint64
_LOW32 = _U(0xFFFFFFFF)
_MULT_HIGH, _MULT_LOW = _U(0x2360ED051FC65DA4), _U(0x4385DF649FCCF645)  # PCG64's multiplier
_MASK52 = _U(0x000FFFFFFFFFFFFF)
_TO_UNIT = 1.0 / 9007199254740992.0  # 2^-53
_ALL64 = (1 << 64) - 1
_SIGNATURE = "void(uint64[::1], float64[::1])"  # (state, out)


@numba.njit(inline="always")
def _next_uint64(state):
    """PCG64's next_uint64: the LCG step (mod 2^128) on state = (hi, lo, inc_hi, inc_lo),
    in place, then the XSL-RR output of the new state."""
    hi, lo = state[0], state[1]
    p = lo * _MULT_LOW
    new_lo = p + state[3]
    carry = _U(1) if new_lo < p else _U(0)
    # the high word of lo * MULT_LOW, from 32-bit halves
    a_lo, a_hi = lo & _LOW32, lo >> _U(32)
    b_lo, b_hi = _MULT_LOW & _LOW32, _MULT_LOW >> _U(32)
    lo_lo, hi_lo, lo_hi = a_lo * b_lo, a_hi * b_lo, a_lo * b_hi
    cross = (lo_lo >> _U(32)) + (hi_lo & _LOW32) + lo_hi
    mul_hi = (hi_lo >> _U(32)) + (cross >> _U(32)) + a_hi * b_hi
    hi = mul_hi + hi * _MULT_LOW + lo * _MULT_HIGH + state[2] + carry
    state[0], state[1] = hi, new_lo
    v = hi ^ new_lo
    rot = hi >> _U(58)
    return (v >> rot) | (v << ((_U(64) - rot) & _U(63)))


@numba.njit(inline="always")
def _next_double(state):
    """NumPy's next_double: the top 53 bits of next_uint64, in [0, 1)."""
    return np.float64(_next_uint64(state) >> _U(11)) * _TO_UNIT


def _fill(state, out):
    """Fill `out` with NumPy's `random_standard_normal`, number by number, from `state`."""
    for i in range(out.shape[0]):
        while True:
            r = _next_uint64(state)
            idx = np.int64(r & _U(0xFF))
            r = r >> _U(8)
            rabs = (r >> _U(1)) & _MASK52
            x = np.float64(rabs) * _WI[idx]
            if r & _U(1):
                x = -x
            if rabs < _KI[idx]:
                out[i] = x  # 99.3% of the numbers
                break
            if idx == 0:  # the tail beyond r
                while True:
                    xx = -_INV_R * math.log1p(-_next_double(state))
                    yy = -math.log1p(-_next_double(state))
                    if yy + yy > xx * xx:
                        break
                out[i] = -(_R + xx) if (rabs >> _U(8)) & _U(1) else _R + xx
                break
            if (_FI[idx - 1] - _FI[idx]) * _next_double(state) + _FI[idx] < math.exp(-0.5 * x * x):
                out[i] = x
                break


def _pcg64_state(bit_generator) -> np.ndarray:
    """(hi, lo, inc_hi, inc_lo) of a PCG64 bit generator."""
    pcg = bit_generator.state["state"]
    return np.array(
        [pcg["state"] >> 64, pcg["state"] & _ALL64, pcg["inc"] >> 64, pcg["inc"] & _ALL64],
        dtype=np.uint64,
    )


def _set_pcg64_state(bit_generator, words: np.ndarray) -> None:
    full = bit_generator.state
    full["state"]["state"] = (int(words[0]) << 64) | int(words[1])
    bit_generator.state = full


def fill_standard_normal(rng: np.random.Generator, out: np.ndarray) -> None:
    """`rng.standard_normal(out=out)`, compiled when `rng` runs on PCG64 (C-contiguous
    float64 `out`): the same numbers, and `rng` left in the same state."""
    generator = rng.bit_generator
    compiled = COMPILED and type(generator) is np.random.PCG64
    if not (compiled and out.dtype == np.float64 and out.flags.c_contiguous):
        rng.standard_normal(out=out)
        return
    words = _pcg64_state(generator)
    _compiled_fill(words, out.reshape(-1))
    _set_pcg64_state(generator, words)


def _self_check() -> bool:
    """Whether the compiled fill gives NumPy's numbers (and state) for a few fixed seeds."""
    for seed in (0, 20260719, 2**63 + 5):
        numpy_rng = np.random.Generator(np.random.PCG64(seed))
        ours = np.random.Generator(np.random.PCG64(seed))
        expected = numpy_rng.standard_normal(65_536)  # ~450 numbers through the rare paths
        got = np.empty(expected.size)
        words = _pcg64_state(ours.bit_generator)
        _compiled_fill(words, got)
        _set_pcg64_state(ours.bit_generator, words)
        if not np.array_equal(got, expected):
            return False
        if ours.bit_generator.random_raw() != numpy_rng.bit_generator.random_raw():
            return False
    return True


COMPILED = False
if ki_double is not None:
    _KI = np.asarray(ki_double, dtype=np.uint64)
    _WI = np.asarray(wi_double, dtype=np.float64)
    _FI = np.asarray(fi_double, dtype=np.float64)
    _R, _INV_R = float(ziggurat_nor_r), float(ziggurat_nor_inv_r)
    _compiled_fill = compile_cached(_fill, _SIGNATURE)
    COMPILED = _self_check()
