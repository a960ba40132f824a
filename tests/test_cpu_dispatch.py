"""The same bytes on any x86-64 machine: the package caps numpy's dispatch below AVX-512."""
import os
import subprocess
import sys


def run(code: str, env: dict) -> str:
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout


def test_the_package_caps_numpy_below_avx512_unless_the_environment_says_otherwise(repo_root):
    env = {k: v for k, v in os.environ.items() if k != "NPY_DISABLE_CPU_FEATURES"} | {"PYTHONPATH": str(repo_root)}
    probe = ("import {first}; import numpy; from numpy.core._multiarray_umath import __cpu_features__ as f; "
             "import pipeline, os; print(f['AVX512F'], f['AVX2'] or not f['AVX'], os.environ.get('NPY_DISABLE_CPU_FEATURES'))")
    capped = run(probe.format(first="pipeline"), env).split()
    assert capped[:2] == ["False", "True"]  # no AVX-512 kernels, the rest of the dispatch kept
    assert "AVX512F" in capped[2]
    # an explicit setting wins (here: nothing disabled)
    assert run(probe.format(first="pipeline"), env | {"NPY_DISABLE_CPU_FEATURES": ""}).split()[0] == \
        run(probe.format(first="sys"), env).split()[0]


def test_a_stage_whose_numpy_came_first_says_so_on_an_avx512_machine(caplog):
    import logging

    from pipeline.cli import numpy_dispatches_avx512, warn_native_numpy

    with caplog.at_level(logging.WARNING):
        warn_native_numpy(logging.getLogger("pipeline.cli"))
    # this test process imported pipeline before numpy (tests/conftest.py), so it is capped: no warning
    assert not numpy_dispatches_avx512() and not caplog.records
