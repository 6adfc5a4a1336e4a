"""The filter's state layout: slices of the error state and of the nominal state vector.

Error state (the order of `NavEstimate.covariance`): δp, δv, δθ, δb_g, δb_a [, δb_r, one per anchor].
Nominal state: p(3) v(3) R(9, row-major world_from_body) b_g(3) b_a(3) [b_r(n)].
"""

from __future__ import annotations

# Error-state slices.
P_, V_, TH_, BG_, BA_ = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)
N_CORE = 15
# Nominal-state slices.
X_P, X_V, X_R, X_BG, X_BA = slice(0, 3), slice(3, 6), slice(6, 15), slice(15, 18), slice(18, 21)
NX_CORE = 21
F_BLOCKS = ((V_, TH_), (V_, BA_), (TH_, TH_))  # the blocks of F that change with every IMU sample
