"""``storage.exact_math``: the C library's rounding, whatever SIMD loops NumPy picks, and a synthetic
corpus that is the same bytes with NumPy's AVX-512 loops switched on or off."""

from __future__ import annotations

import math
from fractions import Fraction
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from storage.exact_math import atan2, cube, exp, solve_2x2

REPO = Path(__file__).resolve().parents[2]


def _exact_solution(m, b):
    """Cramer's rule in rationals: the true solution, rounded once."""
    (a, c), (d, e) = ((Fraction(float(v)) for v in row) for row in m)
    b1, b2 = (Fraction(float(v)) for v in b)
    det = a * e - c * d
    return float((b1 * e - c * b2) / det), float((a * b2 - d * b1) / det), float(det)


def test_solve_2x2_is_a_correct_solve_and_det():
    rng = np.random.default_rng(5)
    for _ in range(500):
        t0, t3 = rng.uniform(-math.pi, math.pi, 2)
        m = np.array([[math.cos(t0), math.cos(t3)], [math.sin(t0), math.sin(t3)]])
        b = rng.uniform(-60, 60, 2)
        (x1, x2), det = solve_2x2(m, b)
        e1, e2, edet = _exact_solution(m, b)
        assert det == pytest.approx(edet, rel=1e-12, abs=1e-15)
        assert det == pytest.approx(np.linalg.det(m), rel=1e-12, abs=1e-15)
        if abs(edet) > 1e-3:  # well-conditioned: close to the exact answer and to LAPACK's
            np.testing.assert_allclose([x1, x2], [e1, e2], rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose([x1, x2], np.linalg.solve(m, b), rtol=1e-12, atol=1e-12)
    # by hand: pivoting swaps rows (|2| > |1|), det keeps the original sign
    (x1, x2), det = solve_2x2([[1.0, 2.0], [2.0, 1.0]], [4.0, 5.0])
    assert (x1, x2, det) == (2.0, 1.0, -3.0)
    (_, _), det = solve_2x2([[1.0, 2.0], [2.0, 4.0]], [1.0, 1.0])
    assert det == 0.0
    assert solve_2x2([[0.0, 1.0], [0.0, 1.0]], [1.0, 1.0])[1] == 0.0


def test_each_function_is_the_c_librarys_value_elementwise():
    rng = np.random.default_rng(3)
    y, x = rng.uniform(-50, 50, (2, 7, 9))
    x[0, :3] = [0.0, -0.0, 1e-300]
    assert atan2(y, x).shape == (7, 9)
    assert [float(v) for v in atan2(y, x).ravel()] == [math.atan2(a, b) for a, b in zip(y.ravel(), x.ravel())]
    assert [float(v) for v in exp(y).ravel()] == [math.exp(v) for v in y.ravel()]
    assert [float(v) for v in cube(x).ravel()] == [math.pow(v, 3.0) for v in x.ravel()]
    # within an ulp of NumPy's own loops (AVX-512 or not), broadcasting and scalars as NumPy's
    np.testing.assert_array_max_ulp(atan2(y, x), np.arctan2(y, x), maxulp=2)
    np.testing.assert_array_max_ulp(exp(y), np.exp(y), maxulp=2)
    np.testing.assert_array_max_ulp(cube(x), x ** 3, maxulp=2)
    assert atan2(y[:, :1], 1.0).shape == (7, 1)
    assert isinstance(atan2(1.0, -1.0), np.floating) and atan2(1.0, -1.0) == pytest.approx(3 * math.pi / 4)
    assert exp(1000.0) == math.inf and exp(-1000.0) == 0.0
    assert exp(np.zeros((0, 3))).shape == (0, 3)


_GENERATE = """
import hashlib, sys
from pathlib import Path
from curator.corpus import generate_corpus
from storage.synthetic import SyntheticConfig
out = Path(sys.argv[1])
generate_corpus(out, 12, 1, seed=13, config=SyntheticConfig(min_agents=6, max_agents=12), workers=1)
print(hashlib.sha256(b"".join(p.read_bytes() for p in sorted(out.rglob("*.parquet")))).hexdigest())
"""


def _generate(out: Path, disable: str | None = None, openblas_core: str | None = None) -> str:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("NPY_DISABLE_CPU_FEATURES", None)
    env.pop("OPENBLAS_CORETYPE", None)
    if disable:
        env["NPY_DISABLE_CPU_FEATURES"] = disable
    if openblas_core:
        env["OPENBLAS_CORETYPE"] = openblas_core
    run = subprocess.run([sys.executable, "-c", _GENERATE, str(out)], env=env, capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    return run.stdout.strip().splitlines()[-1]


def test_a_generated_corpus_does_not_depend_on_numpys_avx512_loops(tmp_path):
    """The same seed, NumPy's AVX-512 loops on (where the CPU has them) and off: the same shard bytes.
    (On a CPU without AVX-512 both runs take the same loops and the check is weaker.)"""
    assert _generate(tmp_path / "simd", None) == _generate(tmp_path / "no-avx512", "X86_V4 AVX512_ICL AVX512_SPR")


def _cpu_flags() -> set[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    line = next((ln for ln in text.splitlines() if ln.startswith("flags")), "")
    return set(line.split(":", 1)[-1].split())


def test_a_generated_corpus_does_not_depend_on_openblas_kernels(tmp_path):
    """OpenBLAS picks kernels by CPU (``OPENBLAS_CORETYPE`` forces a choice): the AVX-512 ones and the
    AVX2 ones, and whatever it picks by itself, give the same shard bytes."""
    flags = _cpu_flags()
    cores = [None] + ["Haswell"] * ("avx2" in flags) + ["SkylakeX"] * ("avx512f" in flags)
    if len(cores) < 2:
        pytest.skip("this CPU runs only OpenBLAS's default kernels")
    digests = {core: _generate(tmp_path / f"core-{core}", openblas_core=core) for core in cores}
    assert len(set(digests.values())) == 1, digests
