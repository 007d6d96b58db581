"""Test-suite settings applied before torch is imported.

OpenMP's thread count is fixed when torch loads: with ``OMP_NUM_THREADS`` unset, some CPU
kernels (the conv backward here) sum in another order than with one thread even after
``torch.set_num_threads(1)``, so two runs that must agree bit for bit (the README loop
against ``SFLTrainer``) disagree in the last bits on a 2-core machine. The suite's tests are
single-threaded by design; a value set by the caller is kept.
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
