"""The process set-up: made once at the entry point, and none of it at import."""

import json
import os
import subprocess
import sys

import pytest

from tests.helpers import REPO
from tval_ecu.runtime.process import check_prepared, prepare_process


def test_the_set_up_is_made_once_and_kept():
    first = prepare_process()
    assert prepare_process() is first
    assert check_prepared() is first
    assert first.blas_single_threaded


_JIT_SCRIPT = """
import json, os, re
import llvmlite.binding as llvm
from numba.core import registry
from tval_ecu import jit

@jit.kernel
def axpy(x, y, out):
    for i in range(x.shape[0]):
        out[i] = 2.5 * x[i] + y[i]

import numpy as np
x = np.ones(1024)
axpy(x, x, np.empty_like(x))
asm = next(iter(axpy.inspect_asm().values()))
magic = registry.cpu_target.target_context.codegen().magic_tuple()
print(json.dumps({
    "environment": sorted(k for k in os.environ if k.startswith("NUMBA_CPU_")),
    "avx512f": bool(llvm.get_host_cpu_features().get("avx512f", False)),
    "zmm": len(re.findall("%zmm", asm)),
    "cache_key_wide": "-prefer-256-bit" in magic[2],
}))
"""


@pytest.mark.parametrize("bits", ["512", "256"])
def test_the_vector_width_is_numbas_setting_not_the_environment(tmp_path, bits):
    """tval_ecu.jit sets numba's CPU settings, not the process's environment: on an
    AVX-512 host the kernels use 512-bit registers and are cached under that key, unless
    TVAL_JIT_VECTOR_BITS is 256; no NUMBA_CPU_* variable appears either way."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_CPU_")}
    env.update(TVAL_JIT_VECTOR_BITS=bits, NUMBA_CACHE_DIR=str(tmp_path), PYTHONPATH=str(REPO))
    script = tmp_path / "kernel.py"  # a file: numba caches no kernel defined in `-c`
    script.write_text(_JIT_SCRIPT)
    done = subprocess.run(
        [sys.executable, str(script)],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    seen = json.loads(done.stdout)
    assert seen["environment"] == []
    wide = seen["avx512f"] and bits == "512"
    assert seen["cache_key_wide"] == wide
    assert (seen["zmm"] > 0) == wide
