"""How a training starts in its run directory: resumed, fine-tuned (``init=<run>``) or new.

:func:`find_start` decides it once, before anything is built: the run directory (``resume=``,
``train.run_dir``, the API's or Hydra's), and in it the latest checkpoint (a resume, or a
relaunch into a directory that holds one, as a SLURM requeue does; checked to be this run's:
:func:`~po4ncpa_cli.io.resume.check_same_run`), else the ``init=`` run's checkpoint (looked up
here, once), else nothing. :meth:`RunStart.training_state` then gives the built agent its start
and returns the trainer's state (:class:`~po4ncpa_cli.io.run_files.TrainState`): restored from
the checkpoint, or fresh with the ``init=`` networks (recorded in ``init.json``), or fresh with
the action scale estimated from the NCPA screens. Either way the files a killed process left are
removed (:func:`~po4ncpa_cli.io.resume.remove_stale_files`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional

import torch
from omegaconf import DictConfig, OmegaConf

from ..config.sections import TrainSpec
from ..errors import UserError, first_line
from ..ncpa.statistics import estimate_mode_std
from .checkpoint import MALFORMED, CheckpointError, load_checkpoint
from .resume import check_resume_dir, check_same_run, remove_stale_files, resume_target
from .run_dir import EPISODE_FILE, checkpoint_path, read_config
from .run_files import TrainState
from .files import file_sha256, write_json_atomic

#: Agent settings that give the networks' inputs and outputs their meaning: ``init=`` refuses a change.
INIT_SAME_MEANING = ("obs_transform", "obs_scale", "obs_mask_radius", "command_inputs", "action_history",
                     "max_command", "max_increment", "leak", "action_scale")
#: What ``init=`` takes from a checkpoint's agent state: networks, action scale, counters, random state.
INIT_KEYS = ("version", "n_modes", "image_shape", "action_scale", "scale_set", "dynamics", "policy", "rng",
             "episodes_seen", "counters", "n_frames")


def output_dir(cfg: DictConfig, run_dir: Optional[Path] = None) -> Path:
    """The run directory: ``resume`` if resuming, else ``train.run_dir``, else ``run_dir`` (the
    directory the Python API chose for the job, :func:`po4ncpa_cli.api.train`), else Hydra's."""
    return _directory(resume_target(cfg), TrainSpec.from_config(cfg.train, "train"), run_dir)


def _directory(resume: Optional[str], train: TrainSpec, run_dir: Optional[Path]) -> Path:
    """The run directory, its links resolved: the folder the user names may be a link (its own
    choice); inside it, po4ncpa follows none (:func:`~po4ncpa_cli.io.files.atomic_path`)."""
    return _named_directory(resume, train, run_dir).expanduser().resolve()


def _named_directory(resume: Optional[str], train: TrainSpec, run_dir: Optional[Path]) -> Path:
    if resume:
        return Path(resume).expanduser().absolute()
    if train.run_dir:
        return Path(train.run_dir)
    if run_dir is not None:
        return Path(run_dir)
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:
        raise UserError("no run directory: set train.run_dir=<dir> when calling po4ncpa_cli.commands.train.run "
                        "outside Hydra") from None


def init_checkpoint(run: Path, which: str) -> Path:
    """The checkpoint ``init=<run>`` starts from (``which``: latest | best); one-line :class:`UserError` if absent."""
    path = checkpoint_path(run, which)
    if not path.is_file():
        raise UserError(f"init={run}: no checkpoint {path} (train.init_checkpoint={which})")
    return path


@dataclass(frozen=True)
class RunStart:
    """How the training in ``run_dir`` starts: from ``resume`` (its latest checkpoint, read and
    checked), from the networks of ``init_path`` (the checkpoint of the ``init`` run), or new."""

    run_dir: Path
    episodes: int
    seed: int
    resume: Optional[dict[str, Any]] = None
    init: Optional[Path] = None
    init_path: Optional[Path] = None
    init_replay: bool = False

    def training_state(self, agent, sim, log: Callable[[str], None]) -> TrainState:
        """Give the built ``agent`` its start and return the trainer's state; ``log`` gets one line
        for a resumed or a fine-tuned run."""
        if self.resume is not None:
            state = restore(agent, self.resume, checkpoint_path(self.run_dir, "latest"))
            log(f"po4ncpa train: resuming {self.run_dir} at episode {state.episode} of {self.episodes}")
        else:
            state = TrainState()
            if self.init is not None:
                # a kept replay must hold episodes of as many frames as this run's (sim.episode_steps + 1)
                origin = initialise_from(agent, self.init, self.init_path, self.init_replay, sim.episode_steps + 1)
                write_json_atomic(self.run_dir / "init.json", origin)
                log(f"po4ncpa train: fine-tuning from {origin['checkpoint']} (trained {origin['episodes_seen']} "
                    f"episodes; replay {'kept' if origin['replay'] else 'empty'})")
            else:
                agent.set_action_scale(estimate_mode_std(sim.optics, sim.ncpa_spec,
                                                         agent.settings.action_scale_screens, self.seed))
        remove_stale_files(self.run_dir, state.files)
        return state


def find_start(cfg: DictConfig, train: TrainSpec, run_dir: Optional[Path] = None) -> RunStart:
    """How the training of ``cfg`` starts (``run_dir``: where it goes when neither ``resume`` nor
    ``train.run_dir`` names one and no Hydra job runs), decided before anything is built. One-line
    errors for a ``resume=`` directory without a checkpoint, a checkpoint of another run, an
    ``init=`` run without the checkpoint ``train.init_checkpoint`` names."""
    target = resume_target(cfg)
    run_dir = _directory(target, train, run_dir)
    if target:
        check_resume_dir(run_dir, str(run_dir))
    start = {"run_dir": run_dir, "episodes": train.episodes, "seed": int(cfg.seed)}
    latest = checkpoint_path(run_dir, "latest")
    if latest.is_file():
        payload = load_checkpoint(latest)
        check_same_run(payload, cfg, run_dir)
        return RunStart(**start, resume=payload)
    if cfg.get("init"):
        init = Path(str(cfg.init))
        return RunStart(**start, init=init, init_path=init_checkpoint(init, train.init_checkpoint),
                        init_replay=train.init_replay)
    return RunStart(**start)


def restore(agent, payload: dict[str, Any], path: Path) -> TrainState:
    """Load a latest checkpoint's agent, trainer state and torch random state; one-line errors for
    one that does not fit or lists an episode file that is not one of the run's."""
    try:
        agent.load_state_dict(payload["agent"])
        state = TrainState.from_checkpoint(payload["trainer"])
        torch.set_rng_state(payload["rng"]["torch"])
    except MALFORMED as exc:
        raise CheckpointError(f"{path}: checkpoint does not fit this configuration or is incomplete "
                              f"({first_line(exc)[:200]})") from None
    # Its episode file names are data from disk: each must be a file name of the run's episodes/
    # folder as RunFiles writes them (rotation deletes the oldest), never a path.
    bad = next((f for f in state.files if not EPISODE_FILE.fullmatch(f)), None)
    if bad is not None:
        raise UserError(f"{path} lists the episode file {bad[:80]!r}, not a file name of the run's episodes/ folder "
                        "(train_<first>-<last>.h5): refused, nothing is deleted")
    return state


def initialise_from(agent, run: Path, path: Path, with_replay: bool, n_frames: int) -> dict[str, Any]:
    """Load the networks of train run ``run`` (its checkpoint ``path``, :func:`init_checkpoint`)
    into ``agent``, optimisers left fresh, the replay buffer only if ``with_replay``; returns what
    ``init.json`` records. One-line :class:`UserError` for networks that do not fit this agent
    (image size, mode count, network layout, the settings of :data:`INIT_SAME_MEANING`), or a kept
    replay of episodes of other than ``n_frames`` frames."""
    payload = load_checkpoint(path)
    state = payload["agent"]
    n_modes, shape = state.get("n_modes"), tuple(state.get("image_shape", ()))
    if n_modes != agent.n_modes or shape != tuple(agent.spec.image_shape):
        raise UserError(f"init={run}: its networks are for {n_modes} modes and {shape[0]} x {shape[1]} images, not "
                        f"{agent.n_modes} modes and {agent.spec.image_shape[0]} x {agent.spec.image_shape[1]} "
                        "(dm.n_modes, camera.* must match)")
    old = read_config(state.get("agent_config_yaml", "{}"), f"{path} (its agent's config)", sections=())
    was, now = (OmegaConf.select(c, "dynamics", default="cnn") for c in (old, agent.cfg))
    if was != now:
        agent_group = "agent=po4ncpa_optical" if was == "optical" else "agent=po4ncpa (or the run's own CNN preset)"
        raise UserError(f"init={run}: its agent has agent.dynamics={was}, not {now}: fine-tune it with {agent_group}")
    for key in INIT_SAME_MEANING:
        was, now = OmegaConf.select(old, key, default=None), OmegaConf.select(agent.cfg, key, default=None)
        if was != now:
            raise UserError(f"init={run}: its networks were trained with agent.{key}={was!r}, not {now!r}: the "
                            "same inputs would mean something else; set it as the run had it")
    replay = state.get("replay")
    if with_replay and replay is not None and int(replay["n_frames"]) != n_frames:
        raise UserError(f"init={run}: its replay buffer holds episodes of {int(replay['n_frames'])} frames, not "
                        f"{n_frames}: train.init_replay=false, or the run's sim.episode_steps")
    keep = {k: v for k, v in state.items() if k in INIT_KEYS or (with_replay and k == "replay")}
    try:
        agent.load_state_dict(keep)
    except MALFORMED as exc:
        raise UserError(f"init={run}: its networks do not fit this agent's (agent.network.* and "
                        f"agent.ensemble_size must match the run's): {first_line(exc)[:160]}") from None
    return {"init": str(run.resolve()), "checkpoint": str(path.resolve()), "checkpoint_sha256": file_sha256(path),
            "episodes_seen": int(state["episodes_seen"]), "replay": bool(with_replay and "replay" in state)}
