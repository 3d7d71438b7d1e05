"""Deictic and flat DQN: networks, replay, the DQN update and checkpoints (needs torch)."""
