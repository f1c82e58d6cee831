"""Which arithmetic the Meta-World DPO pipeline trains in, chosen by the machine it runs on.

DPO's, DPOP's and the reward model's forward passes can run in bfloat16
(:func:`labcore.learn.pair_training.bfloat16_mean`). That pays off only where the CPU
multiplies bfloat16 matrices in hardware: Intel's AMX tiles, or the AVX512-BF16
instructions (recent Intel Xeons, AMD Zen 4 and later). Elsewhere PyTorch
emulates bfloat16 and an epoch is many times slower than in float32 (one
benchmark: 181 s against 7.4 s on a 2-core AVX2-only EPYC;
``python -m labcore.benchmarks.dpo_epoch``). :func:`machine_precision` reads the
CPU's reported capabilities, through PyTorch's own probe of the instruction set
it dispatches to, so the choice is the same on every run on one machine (a
timed probe could flip between runs and change the numbers).

``LAB_PRECISION=float32`` or ``bfloat16`` overrides the choice (to reproduce a
result file made on another kind of machine, say). Every result records the
arithmetic it used: it is part of the pipeline's scale, and so of each sweep
cell's configuration.
"""

from __future__ import annotations

import os

PRECISIONS = ("float32", "bfloat16")


def bfloat16_units() -> bool:
    """Whether this CPU has bfloat16 matrix units (AMX tiles or AVX512-BF16), as PyTorch detects them."""
    import torch

    return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())


def machine_precision() -> str:
    """``bfloat16`` on a CPU with bfloat16 matrix units, ``float32`` elsewhere; ``LAB_PRECISION`` overrides it."""
    chosen = os.environ.get("LAB_PRECISION", "").strip().lower()
    if chosen:
        if chosen not in PRECISIONS:
            raise ValueError(f"LAB_PRECISION must be one of {', '.join(PRECISIONS)} (or unset, to let the machine choose); "
                             f"got {chosen!r}.")
        return chosen
    return "bfloat16" if bfloat16_units() else "float32"
