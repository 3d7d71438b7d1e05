"""Test-wide settings: one torch thread, as the 2-core CI machine prefers for tiny nets."""

import torch

torch.set_num_threads(1)


def quick_run(out, task, **settings):  # type: ignore[no-untyped-def]
    """A test's training config: CPU, no progress bar, one closing evaluation of 50
    episodes unless ``settings`` say otherwise."""
    from workers.train import TrainConfig

    base = {"device": "cpu", "progress": False, "eval_every": 0, "eval_episodes": 50}
    return TrainConfig(task=task, out=out, **{**base, **settings})
