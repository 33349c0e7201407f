"""Counter-based randomness: a random number is a hash of the integers that name it.

A tree's split dropout or an experience's bag membership is `uniform(seed, tree, node, ...)`, a
pure function of its own keys. So a trial's forests depend only on its own seed and data, never
on which other trials are fitted in the same batch or in which order: fitting B trials together
gives bit-identical trees to fitting each alone.

The hash is splitmix64 (Steele, Lea & Flood 2014) on int64 tensors. Torch has no unsigned 64-bit
arithmetic, so multiplication wraps as two's complement (the same bits as uint64) and the right
shifts are made logical by masking off the sign-extended bits.
"""

from __future__ import annotations

import torch
from torch import Tensor

_GOLDEN_GAMMA = -7046029254386353131  # 0x9E3779B97F4A7C15 as a signed int64
_MIX_1 = -4658895280553007687  # 0xBF58476D1CE4E5B9
_MIX_2 = -7723592293110705685  # 0x94D049BB133111EB


def shift_right_logical(values: Tensor, bits: int, out: Tensor | None = None) -> Tensor:
    """values >> bits as if values were uint64 (torch's >> on int64 is arithmetic); into `out` if given."""
    return torch.bitwise_right_shift(values, bits, out=out).bitwise_and_((1 << (64 - bits)) - 1)


def splitmix64(values: Tensor) -> Tensor:
    """The splitmix64 finaliser of int64 `values` (any shape), int64 out, same shape."""
    z = values + _GOLDEN_GAMMA  # a new tensor: the steps below work in place on it (a fifth faster)
    shifted = torch.empty_like(z)

    def xor_shift(bits: int) -> None:  # z ^= z >>> bits
        z.bitwise_xor_(shift_right_logical(z, bits, out=shifted))

    xor_shift(30)
    z.mul_(_MIX_1)
    xor_shift(27)
    z.mul_(_MIX_2)
    xor_shift(31)
    return z


def hash_keys(*keys: Tensor | int) -> Tensor:
    """One int64 hash of a tuple of integer keys (tensors broadcast together; ints allowed)."""
    if not keys:
        raise ValueError("hash_keys needs at least one key, got none")
    tensors = [key for key in keys if isinstance(key, Tensor)]
    device = tensors[0].device if tensors else None
    state = torch.as_tensor(keys[0], dtype=torch.int64, device=device)
    state = splitmix64(state)
    for key in keys[1:]:
        state = splitmix64(state ^ torch.as_tensor(key, dtype=torch.int64, device=device))
    return state


def uniform(*keys: Tensor | int) -> Tensor:
    """A float64 uniform in [0, 1) per broadcast key tuple: the top 53 bits of `hash_keys`."""
    return shift_right_logical(hash_keys(*keys), 11).double() * (2.0**-53)


def float_bits(values: Tensor) -> Tensor:
    """The bit pattern of `values` as float32, widened to int64: an exact key for a float value."""
    # + 0.0 turns -0.0 into 0.0, so the two zeros are one key.
    return (values.float() + 0.0).contiguous().view(torch.int32).long()
