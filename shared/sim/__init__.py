"""Pybullet simulation: scene, gripper, UR5 twin and depth cameras, one BulletClient each.

It lives in ``shared`` because the rollout workers and the robot client's
simulated backend both drive it.
"""
