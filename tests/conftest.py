import torch

# The suite's tensors are small: one intra-op thread is faster and immune to core contention.
torch.set_num_threads(1)
