"""Test-wide settings: one torch thread, as the 2-core CI machine prefers for tiny nets."""

import torch

torch.set_num_threads(1)
