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

from .conftest import tiny_training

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


@pytest.mark.slow
def test_baseline_evaluation_is_bit_identical_and_seeded(tmp_path):
    run = make_baseline_run(tmp_path)
    po4ncpa("evaluate", f"run={run}", *EVAL, cwd=tmp_path, hash_seed="1")
    po4ncpa("evaluate", f"run={run}", *EVAL, cwd=tmp_path, hash_seed="2")
    from po4ncpa_cli.commands.evaluate import evaluate_run  # another seed: in-process is enough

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


#: A short po4ncpa training (about a second an episode), photon noise on.
TRAIN = tiny_training(True, "train.episodes=3", "train.episodes_per_file=1", "train.progress=none")


def training_datasets(run_dir: Path) -> dict[str, np.ndarray]:
    """Every dataset of a run's episode files, and its final network weights."""
    from po4ncpa_cli.io.checkpoint import load_checkpoint

    out = {f"{p.name}/{k}": v for p in sorted((run_dir / "episodes").glob("*.h5")) for k, v in datasets(p).items()}
    agent = load_checkpoint(run_dir / "checkpoints" / "latest.pt")["agent"]
    out.update({f"{net}/{k}": v.numpy() for net in ("policy", "dynamics") for k, v in agent[net].items()})
    return out


def train_in_process(run_dir: Path, *extra: str) -> Path:
    from po4ncpa_cli.commands.train import run

    return run(compose("train", [*TRAIN, f"train.run_dir={run_dir}", *extra]))


def test_training_is_bit_identical_and_seeded(tmp_path):
    a = training_datasets(train_in_process(tmp_path / "a"))
    b = training_datasets(train_in_process(tmp_path / "b"))
    c = training_datasets(train_in_process(tmp_path / "c", "seed=1"))
    assert len([k for k in a if k.endswith("/images")]) == 3
    assert_identical(a, b, "same seed")
    for key in ("train_000000-000000.h5/episodes/000000/images", "train_000000-000000.h5/episodes/000000/ncpa_coeffs"):
        assert not np.array_equal(a[key], c[key]), f"seed=1 gave the same {key}"
    assert any(not np.array_equal(a[k], c[k]) for k in a if k.startswith("policy/")), "seed=1 gave the same policy"


@pytest.mark.slow
def test_training_is_bit_identical_across_processes(tmp_path):
    """The same training by the console script in two processes with different hash seeds, and
    in this process: identical episode files and weights."""
    for name, hash_seed in (("p1", "1"), ("p2", "2")):
        po4ncpa("train", *TRAIN, f"hydra.run.dir={tmp_path / name}", cwd=tmp_path, hash_seed=hash_seed)
    p1, p2 = training_datasets(tmp_path / "p1"), training_datasets(tmp_path / "p2")
    assert_identical(p1, p2, "two processes")
    assert_identical(p1, training_datasets(train_in_process(tmp_path / "inproc")), "process vs in-process")
