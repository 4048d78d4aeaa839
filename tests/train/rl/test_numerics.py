"""train.rl.numerics: importing ``train`` switches on oneMKL's reproducible branch before torch's first
matrix product, keeps a branch the user chose, and comes too late after a product (the rule its
docstring states). Each case in a fresh interpreter: MKL fixes its branch once per process."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from train.rl.numerics import MKL_CBWR, TRAINER_MKL_CBWR, mkl_branch

PRODUCT = "import torch; torch.nn.Linear(3, 4)(torch.randn(5, 3)); "
REPORT = "from train.rl.numerics import mkl_branch; print(mkl_branch())"


def branch_in_a_fresh_process(code: str, mkl_cbwr: str | None) -> str:
    env = {k: v for k, v in os.environ.items() if k != MKL_CBWR}
    if mkl_cbwr is not None:
        env[MKL_CBWR] = mkl_cbwr
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    return res.stdout.split()[-1]


@pytest.mark.parametrize("code, mkl_cbwr, expected", [
    ("import torch; import train; " + PRODUCT + REPORT, None, TRAINER_MKL_CBWR),  # after import torch: in time
    (PRODUCT + "import train; " + REPORT, None, "BRANCH_OFF"),  # after a product: too late, CNR stays off
], ids=["trainer-default", "too-late"])
def test_importing_train_sets_the_branch_before_the_first_product(code, mkl_cbwr, expected):
    assert branch_in_a_fresh_process(code, mkl_cbwr) == expected


@pytest.mark.parametrize("users_branch", ["AVX2", "COMPATIBLE"])
def test_a_branch_the_user_set_is_kept(users_branch):
    """MKL computes on the branch it gives the user's value without ``train`` (which branch that is
    depends on the CPU: an AMD EPYC runs AVX2 as AUTO), and the variable keeps the user's value."""
    without_train = branch_in_a_fresh_process(PRODUCT + REPORT, users_branch)  # MKL read it before train
    with_train = branch_in_a_fresh_process(
        "import train; " + PRODUCT + REPORT, users_branch)
    assert with_train == without_train
    assert branch_in_a_fresh_process("import os, train; print(os.environ['MKL_CBWR'])", users_branch) == users_branch


@pytest.mark.bitexact
def test_this_test_process_computes_on_the_pinned_branch():
    """tests/conftest.py imports ``train`` first, so the suite runs on the branch in MKL_CBWR
    (the trainer's unless the caller set one: .ci/run's second pass sets another)."""
    import torch

    torch.nn.Linear(3, 4)(torch.randn(5, 3))
    asked = os.environ[MKL_CBWR].removeprefix("BRANCH=").split(",")[0]
    assert mkl_branch() == (asked or "BRANCH_OFF")  # an empty value leaves CNR off
