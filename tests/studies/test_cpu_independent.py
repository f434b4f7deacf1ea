"""A simulated run is the same on every x86-64 CPU: no per-tick number goes through BLAS.

numpy's matrix products, ``np.dot`` and ``np.linalg`` call OpenBLAS, which picks its kernels by
CPU (with or without FMA, other accumulation orders), so their last bits differ from one machine
to the next; the contact dynamics amplify such a bit into another trajectory. The seed-1 study
pinned on one machine (tests/studies/test_golden.py) then failed on another. OpenBLAS can be made
to use another CPU's kernels (``OPENBLAS_CORETYPE``), so one machine can check this.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

# Participant 8's Human run of the seed-1 study: a trial of it ended elsewhere on another CPU's
# kernels before the per-tick numerics left BLAS.
_RUN = """
import hashlib
from studies.protocol import load_protocol
from studies.runner import participant_skill, run_seed, simulate_run
p = load_protocol()
h = hashlib.sha256()
def on_tick(tick):
    r = tick.record
    h.update(r.q_rad.tobytes()); h.update(r.ee_m.tobytes()); h.update(r.a.tobytes())
run = simulate_run(p, "human", participant_skill(1, 7, p.population()), run_seed(1, 7, "human"),
                   on_tick=on_tick)
print(run.ticks, repr(run.grasp_distance_m), h.hexdigest())
"""


def _cpu_flags() -> set[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()


def _kernels() -> list[str]:
    """OpenBLAS core types this CPU can run: SSE3 only, AVX2 with FMA, and AVX-512."""
    flags = _cpu_flags()
    kernels = ["Prescott"]
    if {"avx2", "fma"} <= flags:
        kernels.append("Haswell")
    if {"avx512f", "avx512dq", "avx512bw", "avx512vl"} <= flags:
        kernels.append("SkylakeX")
    return kernels


@pytest.mark.skipif(platform.machine() != "x86_64", reason="OpenBLAS core types are x86-64's")
@pytest.mark.timeout(600)
def test_a_run_is_bit_identical_whatever_blas_kernels_the_cpu_gets() -> None:
    kernels = _kernels()
    if len(kernels) < 2:
        pytest.skip("this CPU runs only one OpenBLAS kernel family")
    outputs = {}
    for core in kernels:
        env = {**os.environ, "OPENBLAS_CORETYPE": core}
        done = subprocess.run(
            [sys.executable, "-c", _RUN],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=500,
            check=False,
        )
        assert done.returncode == 0, done.stderr[-2000:]
        outputs[core] = done.stdout.strip()
    assert len(set(outputs.values())) == 1, outputs
