"""The same scenario and seed give the same bytes whatever the x86-64 CPU's features.

Each run is a fresh ``tval-bench run`` process in its own environment: the compiled
kernels for the host's CPU and for a generic x86-64 one (each with its own numba cache,
so neither loads the other's machine code), and numpy, OpenBLAS and the C library held
to their baseline code paths (no AVX2, FMA or AVX-512). The bus log must be
byte-identical, and so must every recorded array of the run (the plant's states and the
ECU's estimates, far more sensitive than the quantised frames). The scenario is
short-mixed driven by eudc-mixed-real's car (its ``[plant]`` table), so that the plant's
own tyre, relaxation, motors, encoder, coloured noise and bus jitter are checked too.
"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import REPO

pytestmark = pytest.mark.slow


def _host_numpy_features() -> str:
    """The dispatched feature groups above numpy's baseline that this CPU has."""
    umath = importlib.import_module("numpy._core._multiarray_umath")
    has = umath.__cpu_features__
    return " ".join(f for f in umath.__cpu_dispatch__ if has.get(f, False))


SCENARIOS = REPO / "sim_bench" / "data" / "scenarios"


def _scenario(folder: Path) -> Path:
    """short-mixed with eudc-mixed-real's [plant] table."""
    real = (SCENARIOS / "eudc-mixed-real.toml").read_text()
    table = real[real.index("\n[plant]\n") : real.index("\n[[surface]]\n")]
    assert tomllib.loads(table)["plant"]["tyre"] == "own"
    base = (SCENARIOS / "short-mixed.toml").read_text()
    first = base.index("[[surface]]")
    path = folder / "short-mixed-real.toml"
    path.write_text(base[:first] + table + base[first:])
    return path


def _run(out: Path, cache: Path, **env: str) -> Path:
    full = {**os.environ, "NUMBA_CACHE_DIR": str(cache), **env}
    for key in ("NUMBA_CPU_NAME", "NUMBA_CPU_FEATURES", "NPY_DISABLE_CPU_FEATURES"):
        if key not in env:
            full.pop(key, None)
    scenario = _scenario(out.parent)
    cmd = [sys.executable, "-m", "sim_bench.cli", "run", "--scenario", str(scenario)]
    cmd += ["--duration", "12", "--particles", "500", "--no-plots", "--quiet", "--out", str(out)]
    done = subprocess.run(cmd, env=full, capture_output=True, text=True, timeout=1800)
    assert done.returncode == 0, done.stderr[-2000:]
    return out


def _assert_same_run(a: Path, b: Path) -> None:
    assert (a / "bus.log").read_bytes() == (b / "bus.log").read_bytes()
    with np.load(a / "timeseries.npz") as ta, np.load(b / "timeseries.npz") as tb:
        assert sorted(ta.files) == sorted(tb.files)
        differ = [k for k in ta.files if ta[k].tobytes() != tb[k].tobytes()]
    assert differ == []


def test_log_and_arrays_do_not_depend_on_the_cpu(tmp_path):
    host = _run(tmp_path / "host", tmp_path / "cache-host")
    generic = _run(tmp_path / "generic", tmp_path / "cache-generic", NUMBA_CPU_NAME="generic")
    _assert_same_run(host, generic)
    baseline_libs = {
        "OPENBLAS_CORETYPE": "Prescott",
        "GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2,-FMA,-AVX512F",
    }
    features = _host_numpy_features()
    if features:
        baseline_libs["NPY_DISABLE_CPU_FEATURES"] = features
    libs = _run(tmp_path / "libs", tmp_path / "cache-host", **baseline_libs)
    _assert_same_run(host, libs)
