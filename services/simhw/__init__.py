"""Simulated grinding cell: leader and follower arms, belt contact with
material removal on a voxel solid, a structured-light 3D sensor and a
simulated demonstrator, as one hardware process (docs/simhw.md)."""
