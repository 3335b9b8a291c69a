"""The corrected law's state placement on tasks whose rows are dependent by construction.

A tool axis's three components have rank 2, so ``A M^-1 B`` of the Panda's
3-D circle (6 rows, 7 joints) has a structural zero singular value: its plain
condition number is infinite at every pose, and placing states for the
corrected fast law (which redraws poses with cond > 1e3) never ended.
"""
from __future__ import annotations

import subprocess
import sys

import numpy as np

from fjm_codegen.check.verify import kept_condition

from test_spatial import panda_config_or_skip


def _with_singular_values(s, m, n, rng):
    U, _ = np.linalg.qr(rng.normal(size=(m, m)))
    V, _ = np.linalg.qr(rng.normal(size=(n, n)))
    S = np.zeros((m, n))
    S[np.arange(len(s)), np.arange(len(s))] = s
    return U @ S @ V.T


def test_kept_condition_skips_structural_zeros_only():
    rng = np.random.default_rng(3)
    full = _with_singular_values([4.0, 2.0, 1.0, 0.5, 0.25, 0.125], 6, 7, rng)
    deficient = _with_singular_values([4.0, 2.0, 1.0, 0.5, 0.25, 0.0], 6, 7, rng)
    near = _with_singular_values([4.0, 2.0, 1.0, 0.5, 0.25, 4e-9], 6, 7, rng)  # above the cutoff: counted
    got = kept_condition(np.stack([full, deficient, near]))
    assert np.isinf(np.linalg.cond(deficient)) or np.linalg.cond(deficient) > 1e14
    np.testing.assert_allclose(got, [32.0, 16.0, 1e9], rtol=1e-6)
    assert kept_condition(np.zeros((2, 3))) == np.inf


def test_panda_circle_corrected_law_verifies(tmp_path):
    config = panda_config_or_skip(tmp_path)
    out = tmp_path / "gen"
    for args in (["generate", "--out", str(out)], ["verify", "--dir", str(out), "--samples", "40"]):
        run = subprocess.run([sys.executable, "-m", "fjm_codegen", *args, "--config", str(config),
                              "--task", "circle", "--fast-law", "corrected"],
                             capture_output=True, text=True, timeout=600)
        assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    assert "PASS circle" in run.stdout and "states=40" in run.stdout
