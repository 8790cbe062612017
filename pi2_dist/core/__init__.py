"""Pure-numpy core: the PI² update, seeded noise, DMP policies, the optimizer, the task interface.

Nothing under ``pi2_dist.core`` imports zenoh or mujoco.
"""
