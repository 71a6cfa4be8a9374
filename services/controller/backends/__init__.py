"""Arm backends: the simulated cell over Zenoh, and ur-rtde for UR3e + UR5e."""
