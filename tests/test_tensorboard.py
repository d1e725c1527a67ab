"""``train.tensorboard=true``: the columns of ``train_log.csv`` as TensorBoard scalars in
``<run>/tensorboard/``, read back with TensorBoard's own EventAccumulator; a clear line without
the package; a resumed run hides what its killed session wrote after the checkpoint."""

from __future__ import annotations

import builtins
import math

import pytest

from po4ncpa_cli.commands.train import run
from po4ncpa_cli.errors import UserError
from po4ncpa_cli.io.tensorboard import STEP_COLUMN, TEXT_COLUMNS, TENSORBOARD_DIR, ScalarLog
from po4ncpa_cli.io.train_log import LOG_COLUMNS, read_log_rows

from .test_train import small


def _accumulated(log_dir):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(log_dir), size_guidance={"scalars": 0, "tensors": 0})
    acc.Reload()
    return acc


def test_a_training_writes_the_log_columns_as_scalars(tmp_path):
    run_dir = run(small(tmp_path, "train.episodes=3", "train.validate_every=2", "train.validate_episodes=1",
                        "train.tensorboard=true"))
    rows = read_log_rows(run_dir / "train_log.csv")
    acc = _accumulated(run_dir / TENSORBOARD_DIR)
    tags = set(acc.Tags()["scalars"])
    numeric = {k for k in LOG_COLUMNS if k != STEP_COLUMN and k not in TEXT_COLUMNS}
    assert tags == numeric, tags ^ numeric  # every numeric column, nothing else
    for key in numeric:
        # The CSV holds 6 significant digits, the events float32: equal to that precision.
        want = [(int(r["episode"]), r[key]) for r in rows if isinstance(r[key], float) and math.isfinite(r[key])]
        got = [(e.step, e.value) for e in acc.Scalars(key)]
        assert [s for s, _ in got] == [s for s, _ in want], key
        for (_, g), (_, w) in zip(got, want):
            assert g == pytest.approx(w, rel=1e-5, abs=1e-12), key
    # Validation ran after episodes 2 and 3 only: val_* are there, and only there.
    assert [e.step for e in acc.Scalars("val_strehl")] == [1, 2]
    assert [e.step for e in acc.Scalars("mean_strehl")] == [0, 1, 2]


def test_without_the_package_the_training_refuses_in_one_line(tmp_path, monkeypatch):
    real_import = builtins.__import__

    def no_tensorboard(name, *args, **kwargs):
        if name.startswith("torch.utils.tensorboard") or name.startswith("tensorboard"):
            raise ImportError("No module named 'tensorboard'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_tensorboard)
    with pytest.raises(UserError, match=r'^train.tensorboard=true needs the tensorboard package, which is not '
                                        r'installed: pip install -e "\.\[tensorboard\]"'):
        run(small(tmp_path, "train.episodes=1", "train.tensorboard=true"))
    assert not (tmp_path / "run").exists()  # refused before anything was written


def test_off_by_default(tmp_path):
    run_dir = run(small(tmp_path, "train.episodes=1"))
    assert not (run_dir / TENSORBOARD_DIR).exists()


def test_a_resumed_log_purges_what_the_killed_session_wrote_after_its_checkpoint(tmp_path):
    row = {"episode": 0, "frames": 5, "phase": "warmup", "mean_strehl": 0.5}
    first = ScalarLog(tmp_path)
    first.add([dict(row, episode=k, mean_strehl=0.1 * k) for k in range(4)])
    first.close()  # killed after episode 3; its checkpoint was at episode 2
    resumed = ScalarLog(tmp_path, first_episode=2)
    resumed.add([dict(row, episode=k, mean_strehl=0.5 + k) for k in (2, 3)])
    resumed.close()
    values = [(e.step, round(e.value, 4)) for e in _accumulated(tmp_path / TENSORBOARD_DIR).Scalars("mean_strehl")]
    assert values == [(0, 0.0), (1, 0.1), (2, 2.5), (3, 3.5)]
