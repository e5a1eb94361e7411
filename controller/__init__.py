"""headsync controller: audio -> features -> regressor -> motion filter -> mapping -> driver."""

import os as _os
import sys as _sys

# The controller's matrices are small (a 100-frame MFCC block times a 40-band filterbank), so
# OpenBLAS worker threads buy nothing; on a shared 2-core machine they spin and made the
# streaming MFCC over 1 s blocks 16x slower (8.1 vs 0.49 ms CPU per s of audio, measured).
# OpenBLAS reads this when numpy is first imported; a user's own setting wins.
if "numpy" not in _sys.modules:
    _os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
