"""Rollout and training processes: the single-process trainer and greedy evaluation."""
