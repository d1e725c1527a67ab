"""Shared test helpers: configs are composed exactly as the CLI does, then shrunk by overrides."""

from __future__ import annotations

import functools
import os
import tempfile
from pathlib import Path

import pytest

from po4ncpa_cli.config import compose
from po4ncpa_cli.config.sections import NcpaSpec, section
from po4ncpa_cli.optics.system import OpticalSystem


if os.environ.get("PYTEST_XDIST_WORKER"):
    # `make test` runs two pytest-xdist workers on a 2-core machine: one torch thread each, or
    # they oversubscribe the cores (make sets OMP_NUM_THREADS=1 for NumPy's BLAS likewise).
    import torch

    torch.set_num_threads(1)


def tiny_training(noise: bool, *extra: str) -> list[str]:
    """Overrides of a po4ncpa training of about a second an episode (tiny pupil, 3 modes, 5-step
    episodes, one-layer networks, 2 models, 1 warm-up episode; one sub-environment on the HCIPy
    reference engine, not the defaults' 8 on torch), then ``extra``. The CNN agent (``agent=po4ncpa``,
    not the default optical-model agent) unless ``extra`` names another."""
    return ["agent=po4ncpa", "telescope=tiny", "dm.n_modes=3", *([] if noise else ["camera.noise=false"]),
            "sim.episode_steps=5",
            "agent.network.channels=[4]", "agent.network.strides=[2]", "agent.network.hidden=16",
            "agent.ensemble_size=2", "agent.minibatch=8", "agent.action_scale_screens=4", "agent.warmup_episodes=1",
            "agent.dynamics_iters=2", "agent.policy_iters=1", "train.best_window=1", "train.torch_threads=1",
            "train.num_envs=1", "sim.engine=hcipy", *extra]


@functools.lru_cache(maxsize=None)
def cached_optics(*overrides: str) -> OpticalSystem:
    """An OpticalSystem for ``overrides`` of the system config (built once per test session)."""
    return OpticalSystem.from_config(compose("system", overrides))


def ncpa_spec(*overrides: str) -> NcpaSpec:
    """The NCPA record for ``overrides`` of the system config."""
    return section(compose("system", overrides), "ncpa")


@pytest.fixture
def tmp_outputs(tmp_path, monkeypatch):
    """Run from a temporary directory so relative ``outputs/`` paths land there."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


#: The tiny system of the received-file tests: 5 modes, no noise.
TINY_RECEIVED = ("telescope=tiny", "dm.n_modes=5", "camera.noise=false")


@functools.lru_cache(maxsize=None)
def evaluated_template(controllers: str = "") -> Path:
    """One baseline run (agent = open loop, ``TINY_RECEIVED``) with one tiny evaluation (1 episode
    of 3 frames; ``controllers``, e.g. ``"[open_loop,fitting]"``, or the evaluation's default),
    made once per test session; copy it before changing it."""
    from po4ncpa_cli.commands.evaluate import evaluate_run
    from po4ncpa_cli.config import to_yaml

    run = Path(tempfile.mkdtemp(prefix="po4ncpa-evaluated-")) / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "config.yaml").write_text(to_yaml(compose("train", [*TINY_RECEIVED, "agent=open_loop"])))
    chosen = [f"evaluate.controllers={controllers}"] if controllers else []
    evaluate_run(run, ["eval.static.episodes=1", "eval.static.steps=3", "eval.static.discard=1", *chosen,
                       "evaluate.report=false"], log=lambda *a: None)
    return run
