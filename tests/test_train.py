"""``po4ncpa train``: the run directory, budgets, a new screen every episode, resume."""

from __future__ import annotations

import csv
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from po4ncpa_cli.io.checkpoint import load_checkpoint
from po4ncpa_cli.config import ConfigError, compose
from po4ncpa_cli.io.storage import read_episodes
from po4ncpa_cli.commands.train import run
from po4ncpa_cli.io.train_log import LOG_COLUMNS

SMALL = ["agent=po4ncpa", "telescope=tiny", "dm.n_modes=3", "camera.noise=false", "sim.episode_steps=5",
         "agent.network.channels=[4,8]", "agent.network.hidden=16", "agent.ensemble_size=2", "agent.minibatch=8",
         "agent.action_scale_screens=4", "agent.warmup_episodes=1", "agent.dynamics_iters=2", "agent.policy_iters=1",
         "train.best_window=1", "train.progress=none", "train.torch_threads=1", "train.num_envs=1", "sim.engine=hcipy"]


def small(tmp_path: Path, *extra: str, name: str = "run"):
    return compose("train", SMALL + [f"train.run_dir={tmp_path / name}", *extra])


def read_log(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "train_log.csv") as fh:
        return list(csv.DictReader(fh))


def test_train_writes_the_run_directory(tmp_path, caplog):
    cfg = small(tmp_path, "train.episodes=4", "train.episodes_per_file=2", "train.keep_episode_files=1",
                "train.checkpoint_every=2")
    with caplog.at_level(logging.INFO, logger="po4ncpa.train"):  # the training's messages go through logging
        run_dir = run(cfg)
    assert f"run written to {run_dir}" in caplog.messages[-1]
    rows = read_log(run_dir)
    assert [int(r["episode"]) for r in rows] == [0, 1, 2, 3]
    assert tuple(rows[0].keys()) == LOG_COLUMNS
    assert [int(r["frames"]) for r in rows] == [5, 10, 15, 20]
    assert rows[0]["phase"] == "warmup" and rows[1]["phase"] != "warmup"
    assert all(0 < float(r["mean_strehl"]) <= 1 and float(r["dynamics_loss"]) > 0 for r in rows)
    assert (run_dir / "training_curve.png").stat().st_size > 1000
    files = sorted((run_dir / "episodes").glob("*.h5"))
    assert [f.name for f in files] == ["train_000002-000003.h5"], "only keep_episode_files=1 newest file is kept"
    episodes, attrs = read_episodes(files[0])
    assert [e["episode"] for e in episodes] == [2, 3] and attrs["kind"] == "training"
    assert episodes[0]["images"].shape == (6, 33, 33) and episodes[0]["dm_coeffs"].shape == (6, 3)
    latest = load_checkpoint(run_dir / "checkpoints" / "latest.pt")
    assert latest["kind"] == "latest" and latest["trainer"]["episode"] == 4
    assert latest["agent"]["counters"] == {"dynamics_steps": 8, "policy_steps": 4}, "2 and 1 iterations per episode"
    assert len(latest["agent"]["replay"]["obs"]) == 4
    best = load_checkpoint(run_dir / "checkpoints" / "best.pt")
    assert best["kind"] == "best" and "replay" not in best["agent"]


@pytest.mark.parametrize("ncpa", ["static", "dynamic"])
def test_every_training_episode_has_a_new_screen(tmp_path, ncpa):
    run_dir = run(small(tmp_path, "train.episodes=4", "train.episodes_per_file=4", "train.keep_episode_files=2",
                        f"ncpa={ncpa}"))
    (f,) = (run_dir / "episodes").glob("*.h5")
    eps, _ = read_episodes(f)
    first = np.stack([e["ncpa_coeffs"][0] for e in eps])
    assert len(eps) == 4
    for i in range(4):
        for j in range(i):
            assert not np.allclose(first[i], first[j]), f"episodes {j} and {i} replay the same screen"
    frames = np.stack([e["ncpa_coeffs"] for e in eps])  # (episode, frame, mode)
    moving = not np.allclose(frames[:, 0], frames[:, -1])
    assert moving == (ncpa == "dynamic"), "a static screen is constant within its episode, a dynamic one moves"


def test_wall_time_budget_stops_training(tmp_path):
    run_dir = run(small(tmp_path, "train.episodes=100000", "train.max_minutes=0.1"))
    rows = read_log(run_dir)
    assert 1 <= len(rows) < 100000
    assert float(rows[-1]["wall_time_s"]) < 60


def test_resume_continues_bit_for_bit(tmp_path):
    straight = run(small(tmp_path, "train.episodes=4", "train.checkpoint_every=2", name="straight"))
    part = run(small(tmp_path, "train.episodes=2", "train.checkpoint_every=2", name="part"))
    resumed = run(small(tmp_path, "train.episodes=4", "train.checkpoint_every=2", f"train.resume={part}", name="ignored"))
    assert resumed == part
    a = load_checkpoint(straight / "checkpoints" / "latest.pt")["agent"]
    b = load_checkpoint(part / "checkpoints" / "latest.pt")["agent"]
    for key in ("policy", "dynamics"):
        for k, v in a[key].items():
            assert torch.equal(v, b[key][k]), f"{key}.{k} differs after resume"
    assert torch.equal(a["replay"]["obs"], b["replay"]["obs"])
    ra, rb = read_log(straight), read_log(part)
    cols = ["episode", "frames", "phase", "mean_strehl", "mean_reward", "dynamics_loss", "policy_loss"]
    assert [[r[c] for c in cols] for r in ra] == [[r[c] for c in cols] for r in rb]


def test_bad_train_and_agent_values_are_one_line_errors(tmp_path):
    with pytest.raises(ConfigError, match="agent.h_max"):
        run(small(tmp_path, "agent.h_max=1", "agent.h_min=2"))
    with pytest.raises(ConfigError, match="agent.rollout_model"):
        run(small(tmp_path, "agent.rollout_model=median"))
    with pytest.raises(ConfigError, match="po4ncpa train needs agent=po4ncpa_optical"):
        run(compose("train", ["agent=open_loop", f"train.run_dir={tmp_path / 'ol'}"]))


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-GPU error")
def test_cli_train_smoke_and_cuda_error(tmp_path):
    args = [sys.executable, "-m", "po4ncpa_cli.cli", "train"] + [a for a in SMALL if not a.startswith("train.run_dir")]
    done = subprocess.run(args + ["train.episodes=2", f"hydra.run.dir={tmp_path / 'cli'}"], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert (tmp_path / "cli" / ".hydra" / "config.yaml").is_file()
    assert (tmp_path / "cli" / "checkpoints" / "latest.pt").is_file()
    assert f"run written to {tmp_path / 'cli'}" in done.stdout
    # The same messages, timed, in the job's log named after the subcommand.
    assert "[po4ncpa.train][INFO] - po4ncpa train: 2 episodes" in (tmp_path / "cli" / "train.log").read_text()
    bad = subprocess.run(args + ["train.episodes=1", "device=cuda", f"hydra.run.dir={tmp_path / 'cuda'}"],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines()[-1].startswith("po4ncpa: error: device=cuda is not available")


def test_init_fine_tunes_a_trained_run_on_a_changed_system(tmp_path):
    """init=<run>: the networks, action scale and episode count come from that run (no new
    warm-up); the changed system is this config's; init.json says where it came from."""
    from po4ncpa_cli.config.sections import section

    base = run(small(tmp_path, "train.episodes=3", name="base"))
    changed = ["coronagraph.lyot.rotation_deg=3", "dm.gain=0.9", f"init={base}"]
    tuned = run(small(tmp_path, "train.episodes=2", *changed, name="tuned"))
    origin = __import__("json").loads((tuned / "init.json").read_text())
    assert origin["init"] == str(base.resolve()) and origin["episodes_seen"] == 3 and origin["replay"] is False
    before = load_checkpoint(base / "checkpoints" / "latest.pt")["agent"]
    after = load_checkpoint(tuned / "checkpoints" / "latest.pt")
    assert after["agent"]["episodes_seen"] == 5                                # 3 before + 2 here, no warm-up again
    assert torch.equal(after["agent"]["action_scale"], before["action_scale"])
    cfg = __import__("omegaconf").OmegaConf.create(after["config_yaml"])
    assert section(cfg, "dm").gain == 0.9 and section(cfg, "coronagraph").lyot.rotation_deg == 3.0
    # Networks that do not fit: one line naming what differs.
    with pytest.raises(Exception, match=r"init=.*: its networks are for 3 modes and 33 x 33 images, not 4 modes"):
        run(small(tmp_path, "train.episodes=1", "dm.n_modes=4", f"init={base}", name="bad"))
    with pytest.raises(Exception, match=r"init=.*: its networks do not fit this agent's"):
        run(small(tmp_path, "train.episodes=1", "agent.network.hidden=8", f"init={base}", name="bad2"))
    # The default agent is the optical-model one: a CNN run is fine-tuned with agent=po4ncpa.
    with pytest.raises(Exception, match=r"init=.*: its agent has agent.dynamics=cnn, not optical: fine-tune it with "
                                        r"agent=po4ncpa"):
        run(small(tmp_path, "train.episodes=1", "agent=po4ncpa_optical", f"init={base}", name="bad3"))
