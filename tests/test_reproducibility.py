"""Bit-for-bit reproducibility on CPU (issue 6): the same seed and config give identical HDF5
datasets in separate processes (different hash seeds, so nothing may depend on ``hash()``), and
another seed gives other screens and noise."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from po4ncpa_cli.config import compose, to_yaml

#: Tiny system with photon noise on, so that the noise seeding is exercised too.
TINY_NOISY = ["telescope=tiny", "dm.n_modes=5"]
EVAL = ["eval.static.episodes=2", "eval.static.steps=5", "eval.static.discard=1", "evaluate.batch_episodes=2",
        "evaluate.report=false"]


def po4ncpa(*args, cwd, hash_seed: str = "0", timeout=600):
    env = dict(os.environ, PYTHONHASHSEED=hash_seed)
    res = subprocess.run([sys.executable, "-m", "po4ncpa_cli.cli", *args], capture_output=True, text=True, cwd=cwd,
                         timeout=timeout, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    return res


def datasets(path: Path) -> dict[str, np.ndarray]:
    """Every dataset of an HDF5 file by its path (attributes, which hold times, left out)."""
    out: dict[str, np.ndarray] = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
    return out


def assert_identical(a: dict[str, np.ndarray], b: dict[str, np.ndarray], label: str) -> None:
    assert sorted(a) == sorted(b), label
    for key in a:
        assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, f"{label}: {key}"
        assert a[key].tobytes() == b[key].tobytes(), f"{label}: {key} differs"


def make_baseline_run(root: Path) -> Path:
    run = root / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "config.yaml").write_text(to_yaml(compose("train", [*TINY_NOISY, "agent=open_loop"])))
    return run


def eval_files(run: Path) -> list[dict[Path, dict]]:
    """Datasets of each evaluation of ``run`` (oldest first): {file name: datasets}."""
    return [{p.name: datasets(p) for p in sorted(d.glob("episodes_*.h5"))} for d in sorted((run / "eval").iterdir())]


def test_baseline_evaluation_is_bit_identical_and_seeded(tmp_path):
    run = make_baseline_run(tmp_path)
    po4ncpa("evaluate", f"run={run}", *EVAL, cwd=tmp_path, hash_seed="1")
    po4ncpa("evaluate", f"run={run}", *EVAL, cwd=tmp_path, hash_seed="2")
    from po4ncpa_cli.evaluate import evaluate_run  # another seed: in-process is enough

    evaluate_run(run, [*EVAL, "eval.seed=1"], log=lambda *a: None)
    first, second, other = eval_files(run)
    assert sorted(first) == ["episodes_fitting.h5", "episodes_fitting_delay.h5", "episodes_open_loop.h5"]
    for name in first:
        assert_identical(first[name], second[name], name)
    ol, ol_other = first["episodes_open_loop.h5"], other["episodes_open_loop.h5"]
    for key in ("episodes/100000/images", "episodes/100000/ncpa_coeffs"):
        assert not np.array_equal(ol[key], ol_other[key]), f"eval.seed=1 gave the same {key}"
    # photon noise is on: two episodes of one run differ, and so do frames of one static episode
    assert not np.array_equal(ol["episodes/100000/images"][1], ol["episodes/100000/images"][2])
