"""Index helpers of the hard forest: `flatnonzero`, the indices of a 1-d mask's true elements, by
NumPy on the CPU, and `INT32_LIMIT`.

torch's CPU `nonzero` takes 1.7-4.6 ns per element on the masks the hard forest's level loop
compacts with (0.6-0.9 M elements, 10-90% set: 0.9-4.0 ms), NumPy's `flatnonzero` 0.3-0.45 ns
(0.26-0.38 ms), with the same result; a B = 30 fit makes ~160 such calls. Other devices use torch.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

# Counts and indices are int32 while the values they can take stay below this (int32 gathers
# and index_add_ are faster than int64), int64 past it: a level's histogram counts while its
# total count (sample weights x inputs) does, the routed samples' arrays, the walk's offsets.
INT32_LIMIT = 2**31


def flatnonzero(mask: Tensor) -> Tensor:
    """mask [n] bool -> the positions of its true elements, ascending, [count] int64."""
    if mask.dim() != 1 or mask.dtype != torch.bool:
        raise ValueError(f"mask must be 1-d bool, got {mask.dtype} of shape {tuple(mask.shape)}")
    if mask.device.type != "cpu":
        return mask.nonzero().squeeze(1)
    positions = torch.from_numpy(np.flatnonzero(mask.numpy()))
    return positions if positions.dtype == torch.int64 else positions.long()  # NumPy's intp: int64 on 64-bit
