"""LCFA: Local Contact-Force Adaptation (paper, "Local Contact-Force Adaptation").

A recurrent policy imitates how the demonstrator adapts the normal force to
keep the tangential force near 4 N: follower states in, the next leader state
out, at 20 Hz. See docs/lcfa.md.
"""
