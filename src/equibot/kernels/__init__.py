"""Optional hand-written CPU kernels, registered as torch custom ops; nothing in :mod:`equibot.nn`
imports them. :mod:`equibot.kernels.fewcol` (the ``fewcol`` extra: a C compiler and an AVX2 CPU)
and the layer swap that applies it, :mod:`equibot.kernels.fewcol_modules`
(``policy.optimize_for_inference("fewcol")``)."""
