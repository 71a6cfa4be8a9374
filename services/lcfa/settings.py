"""LCFA settings (section ``[lcfa]``)."""
DEFAULTS = {
    # checkpoint the service serves; "" or a missing file: the service stays
    # up, says so in lcfa/status and publishes nothing
    "model": "models/lcfa.pt",
    "device": "auto",          # auto (cuda when available) | cpu | cuda | cuda:N
    "threads": 1,              # CPU threads for inference (the paper's figure is per step on one core)
    "cpus": [],                # pin the service to these CPUs (empty: leave affinity alone)
    "fifo_priority": 0,        # SCHED_FIFO priority for the service (0: normal scheduling); the
                               # policy tick then is not preempted by the host's other work
    "decimation": 50,          # control ticks per policy step: 1 kHz / 50 = 20 Hz
    # the control tick of the follower states (= controller.period_s: 1 kHz on
    # simhw, 500 Hz on a UR). Training records it in the checkpoint, and the
    # service refuses a policy whose rate (decimation x period) differs
    "period_s": 0.001,
    "window": 20,              # n: policy steps of truncated back-propagation through time
    "hidden": 512,             # LSTM units per layer (paper: 512)
    "layers": 4,               # LSTM layers (paper: 4)
    "clip_margin": 0.1,        # setpoints are clipped to the training range widened by this fraction each side
    # The one training recipe: `train`'s defaults, and so what grind, demo,
    # collect/train and the experiment use (docs/lcfa.md, "Recipe"). 150
    # epochs, 2 phases, patience 20: the paper-size policy that adapted F_N
    # on WP-S1..S5 (docs/lcfa.md, "Closed loop"); 40 epochs did not.
    "train": {
        "epochs": 150,
        "lr": 1e-3,
        "batch": 16,           # sequences per batch
        "patience": 20,        # epochs without a better validation loss before stopping
        "val_fraction": 0.2,   # share of episodes held out (at least one when there are two or more)
        "phases": 2,           # decimation phases used as extra training sequences (1 = only seq % 50 == 0)
        "grad_clip": 1.0,
        "shift_mm": 15.0,      # random normal-position offset per training sequence (train.shift_positions)
        "input_noise": 0.0,    # Gaussian noise on the inputs while training, in units of each input's spread
        # each demonstration ends at its last demonstrated tick: the controller's
        # retract is not learned (it taught policies to pull back after ~3 s of
        # contact and run away, docs/lcfa.md "Why policies fail")
        "end_at_demonstration": True,
        "seed": 0,
        "threads": 0,          # torch threads for training (0: torch's default); small models train faster on 1
    },
}
