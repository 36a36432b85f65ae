"""Suite-wide settings.

One torch thread per test process: CI runs pytest with 2 xdist workers on 2 cores, and torch's
default of one OpenMP thread per core oversubscribes them. Measured on this machine, a tiny
training step took 0.75 s with one thread and 3-8 s with two threads competing with another
process (OpenMP threads spin while they wait). Subprocesses the tests start inherit the variable.
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch

torch.set_num_threads(1)
