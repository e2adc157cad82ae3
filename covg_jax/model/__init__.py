"""The robot and its world: pinhole camera (eq. 3-5), base + pan-tilt kinematics (eq. 6-8), the 2D
lidar (eq. 9-10), scenes and the online depth estimate. Imports only ``covg_jax.config`` below it."""
