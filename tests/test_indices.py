"""flatnonzero equals torch's nonzero."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from vanir_torch.model.indices import flatnonzero


@settings(max_examples=50, deadline=None)
@given(st.lists(st.booleans(), max_size=300), st.integers(1, 3))
def test_flatnonzero_gives_the_true_positions_in_order(values, step):
    mask = torch.tensor(values, dtype=torch.bool)[::step]  # strided views too
    positions = flatnonzero(mask)
    assert positions.dtype == torch.int64
    assert torch.equal(positions, mask.nonzero().squeeze(1))


def test_flatnonzero_names_a_bad_mask():
    with pytest.raises(ValueError, match="1-d bool.*torch.int64"):
        flatnonzero(torch.ones(3, dtype=torch.int64))
    with pytest.raises(ValueError, match=r"shape \(2, 2\)"):
        flatnonzero(torch.ones(2, 2, dtype=torch.bool))
