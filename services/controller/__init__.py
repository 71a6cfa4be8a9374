"""The bilateral controller: the paper's hybrid position/force law at 1 kHz,
segment and move execution, safety, and the arm backends (simhw, UR)."""
