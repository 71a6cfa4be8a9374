"""gcsp: global cutting-surface planning (MPC over cutting planes)."""
