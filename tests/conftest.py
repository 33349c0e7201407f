import pytest
import torch

from envs.lightworld import LightWorld

# The suite's tensors are small: one intra-op thread is faster and immune to core contention.
torch.set_num_threads(1)


@pytest.fixture(scope="module")
def world():
    """Light World with the paper's dynamics."""
    return LightWorld("paper")
