"""The simulated world and its sensor: what the robot would see and what is really there.

``world.py`` is the pure simulator (robot dynamics, obstacle motion, laser
ray casting, collision and clearance); ``oracle.py`` builds the dynamic grids
of the paper's "perfect knowledge" and "Gaussian velocity uncertainty" inputs
straight from the simulator's truth. Both are pure: no bus, no clock.
"""
