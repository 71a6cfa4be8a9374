"""The DecompGrind loop: observe -> plan -> approach -> grind segment -> ..."""
