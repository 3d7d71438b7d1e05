"""Pybullet simulation for the rollout workers, each on its own BulletClient."""
