"""oneMKL's conditional numerical reproducibility (CNR), switched on before torch first calls MKL.

torch's CPU wheel does its matrix products in oneMKL. With ``MKL_CBWR`` unset, MKL chooses its
kernels per call by its own dispatch; on an AMD EPYC (measured) it then sums a batch of K products
[K, in, out] in another order than the same product alone (K = 1), so a population of agents
trained together no longer equals its agents trained alone (tests/train/rl/test_ddpg.py,
tests/train/rl/test_training_loop.py). In CNR mode (any branch: AUTO, AVX2, COMPATIBLE) the two agree.

MKL reads ``MKL_CBWR`` once, at its first call, not when torch is imported: set after
``import torch`` but before the first matrix product it takes effect, set after one it is ignored
(measured with MKL's own ``mkl_serv_cbwr_get``; see ``mkl_branch``). Importing the ``train``
package sets it (``train/__init__.py``), so every training entry has it: cf-train, cf-sweep and
its Ray workers (which inherit the driver's environment and import ``train`` to unpickle a trial),
cf-bench, ``gymnasium.make("CarFollowing-v0")`` and the tests (``tests/conftest.py``). A value the
user set is kept. docs/reproducibility.md says what each setting promises.
"""

from __future__ import annotations

import ctypes
import os
from collections.abc import MutableMapping
from pathlib import Path

MKL_CBWR = "MKL_CBWR"
"""The environment variable oneMKL reads its CNR branch from."""

TRAINER_MKL_CBWR = "AUTO"
"""The branch the trainer asks for when the user set none: CNR on the branch MKL's own dispatch would
pick. On an AVX-512 Intel Xeon it computes bit for bit what MKL_CBWR unset does (the same weights after
300 population updates of the fast and paper presets) at the same speed, so the figures measured before
this setting still reproduce; AVX2 and COMPATIBLE give other weights there (other kernels) and
COMPATIBLE runs slower. On an AMD EPYC, AUTO, AVX2 and COMPATIBLE each make batched = alone hold; on the
Intel Xeon AVX2 breaks it (tests/train/rl/test_ddpg.py::test_batched_equals_unbatched_step_for_step[paper], step 1),
so AVX2 is no branch to pin for every CPU."""

_BRANCH_NAMES = {0: "OFF", 1: "BRANCH_OFF", 2: "AUTO", 3: "COMPATIBLE", 4: "SSE2", 6: "SSSE3", 7: "SSE4_1",
                 8: "SSE4_2", 9: "AVX", 10: "AVX2", 11: "AVX512_MIC", 12: "AVX512", 13: "AVX512_MIC_E1",
                 14: "AVX512_E1"}
"""MKL's named constants for CNR control (mkl_cbwr.h): BRANCH_OFF is CNR off."""
_STRICT = 0x10000
_GET_BRANCH = 1  # MKL_CBWR_BRANCH


def pin_mkl_branch(environ: MutableMapping[str, str] = os.environ) -> str:
    """Set ``MKL_CBWR`` to ``TRAINER_MKL_CBWR`` unless it is already set; return the value in effect."""
    return environ.setdefault(MKL_CBWR, TRAINER_MKL_CBWR)


def mkl_branch() -> str | None:
    """The CNR branch torch's MKL computes with ("AUTO", "AVX2", ..., "BRANCH_OFF" for CNR off), or
    None where torch has no MKL. Reading it fixes MKL's branch: call it after the setting."""
    import torch

    if not torch.backends.mkl.is_available():
        return None
    try:
        lib = ctypes.CDLL(str(Path(torch.__file__).parent / "lib" / "libtorch_cpu.so"))
        value = lib.mkl_serv_cbwr_get(_GET_BRANCH)
    except (OSError, AttributeError):  # another build of torch (MKL linked otherwise)
        return None
    return _BRANCH_NAMES.get(value & ~_STRICT, str(value)) + (",STRICT" if value & _STRICT else "")
