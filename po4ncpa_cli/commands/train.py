"""``po4ncpa train``: train PO4NCPA by interacting with the simulation.

The run directory (Hydra's output directory, ``outputs/train/<coronagraph>_<ncpa>/<time>``, or
``train.run_dir``) receives::

    .hydra/                   resolved config and overrides (written by Hydra)
    checkpoints/latest.pt     everything to resume (see po4ncpa_cli.io.checkpoint)
    checkpoints/best.pt       networks of the best validation Strehl so far
    train_log.csv             one row per episode (po4ncpa_cli.io.train_log)
    tensorboard/              train.tensorboard=true: the same columns as TensorBoard scalars (po4ncpa_cli.io.tensorboard)
    training_curve.png        Strehl, residual RMS and losses against episode, redrawn as it runs
    calibration.json          agent.dynamics=optical: every calibration (gains, flux, registration)
    episodes/train_<first>-<last>.h5   training episodes (po4ncpa_cli.io.storage layout); the
                              train.keep_episode_files most recent files are kept

Budget: ``train.episodes`` episodes or ``train.max_minutes`` of wall time, whichever ends first. The
wall time counts from the start of :func:`run` (building the simulation included) and adds up over
resumed sessions; a batch of episodes is not started when the last one's duration would overrun it.

Resume: ``resume=<run dir>`` (or ``train.resume``) continues that run from its latest checkpoint,
in that directory; a run started in a directory that already holds a checkpoint (a relaunch with
the same ``hydra.run.dir``, as a SLURM requeue does) resumes automatically. The checkpoint holds
the networks, both Adam states, the replay buffer, the episode counter, the log rows, the episodes
not yet in an HDF5 file and every random generator (torch CPU, the agent's NumPy Generator; the
screens and noise are seeded by ``(seed, episode)``), so a resumed run repeats the episodes after
the checkpoint exactly as the uninterrupted run had them and continues bit for bit: no episode is
lost or duplicated in the log or the HDF5 files. The config must be the run's own (all but
``train.*``, ``device`` and ``resume``; checked here and, before Hydra writes anything into the
directory, by the CLI; :mod:`po4ncpa_cli.io.resume`). On (re)start, temporary files of a
killed process and episode files written after the checkpoint are removed (they are written
again). A lock (``<run>/train.lock``) keeps a second ``po4ncpa train`` out of a directory in use.

Failures: a non-finite loss, network weight or image stops the run before anything of that
episode is saved (:class:`~po4ncpa_cli.errors.RunFailure`, exit 1, naming the last good checkpoint).
"""

from __future__ import annotations

import math
import re
import sys
import time
import logging
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from ..agents import AgentSpec, make_agent
from ..agents.po4ncpa import AGENT_CHECKS
from ..config import recorded_config, to_yaml, validate
from ..config.budget import check_memory
from ..devices import resolve_device
from ..errors import ConfigError, RunFailure, UserError, console_logging, first_line
from ..io.checkpoint import BEST, LATEST, MALFORMED, CheckpointError, checkpoint_dir, load_checkpoint, save_checkpoint
from ..evaluation import file_sha256
from ..io.resume import check_resume_dir, check_same_run, lock_run_dir, remove_stale_files, resume_target
from ..io.storage import run_metadata, write_episodes, write_json_atomic
from ..io.tensorboard import ScalarLog, summary_writer_class
from ..io.train_log import write_log
from ..metrics import NM, modal_errors, rmse_statistics
from ..ncpa.statistics import estimate_mode_std
from ..report.figures import figure_training_curve
from ..runner import FIRST_KEPT_FRAME, run_episodes, summarize, to_storage
from ..sim.simulator import Simulator

#: The training's messages: under ``po4ncpa train`` Hydra's job logging sends them to the console
#: and to ``<run>/train.log``; called from Python with no logging set up,
#: :func:`~po4ncpa_cli.errors.console_logging` prints them.
LOG = logging.getLogger("po4ncpa.train")


#: First episode index of the validation screens (of the run's seed): disjoint from training
#: (0, 1, ...) and from ``po4ncpa evaluate`` (``eval.first_episode``, 100000).
VALIDATION_FIRST_EPISODE = 90000


def output_dir(cfg: DictConfig, run_dir: Optional[Path] = None) -> Path:
    """The run directory: ``resume`` if resuming, else ``train.run_dir``, else ``run_dir`` (the
    directory the Python API chose for the job, :func:`po4ncpa_cli.api.train`), else Hydra's."""
    if resume_target(cfg):
        return Path(resume_target(cfg)).expanduser().absolute()
    if cfg.train.get("run_dir"):
        return Path(str(cfg.train.run_dir))
    if run_dir is not None:
        return Path(run_dir)
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:
        raise UserError("no run directory: set train.run_dir=<dir> when calling po4ncpa_cli.commands.train.run "
                        "outside Hydra") from None


def crossed(count: int, every: int, n_new: int) -> bool:
    """The last ``n_new`` episodes took the episode count to ``count``, past a multiple of ``every``."""
    return count // every > (count - n_new) // every


def validation_run(sim: Simulator, agent, seed: int, n_episodes: int) -> dict[str, float]:
    """The policy without exploration on the validation screens: mean Strehl, median modal RMSE
    (nm) and mean reward over the kept frames. Leaves the agent's training state as it was."""
    explore, agent.explore = agent.explore, False
    try:
        res = run_episodes(sim, agent, seed, range(VALIDATION_FIRST_EPISODE, VALIDATION_FIRST_EPISODE + n_episodes),
                           keep_images=False)
    finally:
        agent.explore = explore
    rmse = rmse_statistics(modal_errors(res["ncpa_coeffs"], res["dm_coeffs"]), FIRST_KEPT_FRAME)["median"]
    return {"val_strehl": summarize(res)["strehl"], "val_modal_rmse_nm": rmse * NM,
            "val_reward": float(np.mean(res["reward"][:, FIRST_KEPT_FRAME:]))}


def _finite(obj: Any) -> bool:
    """Every floating tensor or array inside ``obj`` (dicts, lists) is finite."""
    if isinstance(obj, torch.Tensor):
        return not obj.is_floating_point() or bool(torch.isfinite(obj).all())
    if isinstance(obj, np.ndarray):
        return obj.dtype.kind != "f" or bool(np.isfinite(obj).all())
    if isinstance(obj, dict):
        return all(_finite(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return all(_finite(v) for v in obj)
    return True


# ------------------------------------------------------------------------------------------------
# What a run keeps between batches, and what it writes
# ------------------------------------------------------------------------------------------------
@dataclass
class TrainState:
    """The trainer's part of a checkpoint: next episode, frames so far, best validation score,
    wall time of the earlier sessions, the log rows, the episodes not yet in an HDF5 file, and
    the names of the episode files kept."""

    episode: int = 0
    frames: int = 0
    best_score: float = -math.inf
    elapsed_s: float = 0.0
    log: list[dict[str, Any]] = field(default_factory=list)
    pending: list[dict[str, Any]] = field(default_factory=list)
    files: list[str] = field(default_factory=list)

    @classmethod
    def from_checkpoint(cls, t: dict[str, Any]) -> "TrainState":
        pending = [{k: (v.numpy() if isinstance(v, torch.Tensor) else v) for k, v in ep.items()} for ep in t["pending"]]
        return cls(int(t["episode"]), int(t["frames"]), float(t["best_score"]), float(t["elapsed_s"]),
                   [dict(r) for r in t["log"]], pending, [str(f) for f in t["files"]])

    def to_checkpoint(self, elapsed_s: float, full: bool) -> dict[str, Any]:
        pending = [{k: (torch.from_numpy(np.ascontiguousarray(v)) if isinstance(v, np.ndarray) else v)
                    for k, v in ep.items()} for ep in self.pending] if full else []
        return {"episode": self.episode, "frames": self.frames, "best_score": self.best_score, "elapsed_s": elapsed_s,
                "log": self.log, "files": self.files, "pending": pending}


#: The name of an episode file of a training (``episodes/train_<first>-<last>.h5``).
EPISODE_FILE = re.compile(r"train_\d{6,}-\d{6,}\.h5")


class RunFiles:
    """Everything a training writes into its run directory (each file atomically): episode
    chunks, the two checkpoints, the log and the training curve."""

    def __init__(self, run_dir: Path, cfg: DictConfig, optics, first_episode: int = 0):
        self.run_dir, self.ckpt_dir, self.episodes_dir = run_dir, checkpoint_dir(run_dir), run_dir / "episodes"
        #: ``train.tensorboard=true``: the log's rows as TensorBoard scalars too (a run recorded
        #: before the key existed has none).
        self.scalars = ScalarLog(run_dir, first_episode) \
            if OmegaConf.select(cfg, "train.tensorboard", default=False) else None
        self.config_yaml = to_yaml(cfg)
        self.attrs = run_metadata(cfg, optics) | {"kind": "training"}
        self.keep_files, self.per_file = int(cfg.train.keep_episode_files), int(cfg.train.episodes_per_file)
        self.title = (f"PO4NCPA training: {cfg.coronagraph.type} {cfg.ncpa.mode}, {cfg.dm.n_modes} modes, "
                      f"seed {int(cfg.seed)}")

    def last_good(self) -> str:
        if not (self.ckpt_dir / LATEST).is_file():
            return "nothing was saved (no checkpoint yet)"
        return f"nothing of it was saved; the last good checkpoint is {self.ckpt_dir / LATEST}"

    def episodes(self, state: TrainState, force: bool) -> None:
        """Write the pending episodes as one HDF5 chunk once there are ``episodes_per_file`` (or
        ``force``); keep the ``keep_episode_files`` most recent chunks."""
        if not state.pending or (len(state.pending) < self.per_file and not force):
            return
        if self.keep_files == 0:
            state.pending = []
            return
        name = f"train_{state.pending[0]['episode']:06d}-{state.pending[-1]['episode']:06d}.h5"
        write_episodes(self.episodes_dir / name, state.pending, self.attrs)
        state.files = [f for f in state.files if f != name] + [name]
        while len(state.files) > self.keep_files:
            (self.episodes_dir / state.files.pop(0)).unlink(missing_ok=True)
        state.pending = []

    def best(self, agent, state: TrainState, elapsed_s: float) -> None:
        save_checkpoint(self.ckpt_dir / BEST, "best", self.config_yaml,
                        agent.state_dict(include_replay=False, include_optimizers=False),
                        state.to_checkpoint(elapsed_s, full=False))

    def latest(self, agent, state: TrainState, elapsed_s: float) -> None:
        save_checkpoint(self.ckpt_dir / LATEST, "latest", self.config_yaml, agent.state_dict(),
                        state.to_checkpoint(elapsed_s, full=True))

    def log(self, state: TrainState, rows: list[dict[str, Any]]) -> None:
        """``train_log.csv`` (all of ``state.log``) and, with TensorBoard on, the new ``rows``."""
        write_log(self.run_dir / "train_log.csv", state.log)
        if self.scalars is not None:
            self.scalars.add(rows)

    def close(self) -> None:
        if self.scalars is not None:
            self.scalars.close()

    def calibration(self, agent) -> None:
        """``calibration.json``: every calibration of an optical-model agent (none for the CNN one)."""
        records = getattr(agent, "calibrations", None)
        if records:
            write_json_atomic(self.run_dir / "calibration.json", records)

    def curve(self, state: TrainState) -> None:
        figure_training_curve(state.log, self.run_dir / "training_curve.png", self.title)


class Progress:
    """tqdm bar on a terminal; on a non-interactive stream, one line every ``every`` episodes."""

    def __init__(self, mode: str, total: int, initial: int, every: int):
        if mode == "auto":
            mode = "bar" if sys.stderr.isatty() else "lines"
        self.mode, self.every, self.bar = mode, every, None
        if mode == "bar":
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="ep", dynamic_ncols=True, desc="po4ncpa train")

    def update(self, n: int, row: dict[str, Any]) -> None:
        text = (f"Strehl={row['mean_strehl']:.4f} rms={row['mean_residual_rms_nm']:.0f}nm "
                f"dyn={row['dynamics_loss']:.3g} pol={row['policy_loss']:.3g} [{row['phase']}]")
        if self.bar is not None:
            self.bar.set_postfix_str(text, refresh=False)
            self.bar.update(n)
        elif self.mode == "lines" and crossed(row["episode"] + 1, self.every, n):
            LOG.info(f"po4ncpa train: episode {row['episode'] + 1} ({row['frames']} frames, {row['wall_time_s']:.0f} s): {text}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# ------------------------------------------------------------------------------------------------
# The training loop
# ------------------------------------------------------------------------------------------------
def _load_resume(cfg: DictConfig, run_dir: Path) -> Optional[dict[str, Any]]:
    """The latest checkpoint of ``run_dir`` if there is one (``resume=<dir>``, or a relaunch into a
    run directory, as a SLURM requeue does), checked to be this run's; else None."""
    latest_path = checkpoint_dir(run_dir) / LATEST
    if resume_target(cfg):
        check_resume_dir(run_dir, str(run_dir))
    if not latest_path.is_file():
        return None
    payload = load_checkpoint(latest_path)
    check_same_run(payload, cfg, run_dir)
    return payload


def _restore(agent, payload: dict[str, Any], path: Path) -> TrainState:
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


#: Agent settings that give the networks' inputs and outputs their meaning: ``init=`` refuses a change.
INIT_SAME_MEANING = ("obs_transform", "obs_scale", "obs_mask_radius", "command_inputs", "action_history",
                     "max_command", "max_increment", "leak", "action_scale")
#: What ``init=`` takes from a checkpoint's agent state: networks, action scale, counters, random state.
INIT_KEYS = ("version", "n_modes", "image_shape", "action_scale", "scale_set", "dynamics", "policy", "rng",
             "episodes_seen", "counters", "n_frames")


def init_checkpoint(run: Path, which: str) -> Path:
    """The checkpoint ``init=<run>`` starts from (``which``: latest | best); one-line :class:`UserError` if absent."""
    path = checkpoint_dir(run) / (BEST if which == "best" else LATEST)
    if not path.is_file():
        raise UserError(f"init={run}: no checkpoint {path} (train.init_checkpoint={which})")
    return path


def initialise_from(agent, run: Path, which: str, with_replay: bool, n_frames: int) -> dict[str, Any]:
    """Load the networks of train run ``run`` (checkpoint ``which``: latest | best) into ``agent``,
    optimisers left fresh, the replay buffer only if ``with_replay``; returns what ``init.json``
    records. One-line :class:`UserError` for a run without that checkpoint or whose networks do
    not fit this agent (image size, mode count, network layout, the settings of
    :data:`INIT_SAME_MEANING`), or a kept replay of episodes of other than ``n_frames`` frames."""
    path = init_checkpoint(run, which)
    payload = load_checkpoint(path)
    state = payload["agent"]
    n_modes, shape = state.get("n_modes"), tuple(state.get("image_shape", ()))
    if n_modes != agent.n_modes or shape != tuple(agent.spec.image_shape):
        raise UserError(f"init={run}: its networks are for {n_modes} modes and {shape[0]} x {shape[1]} images, not "
                        f"{agent.n_modes} modes and {agent.spec.image_shape[0]} x {agent.spec.image_shape[1]} "
                        "(dm.n_modes, camera.* must match)")
    old = recorded_config(state.get("agent_config_yaml", "{}"))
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


def _check_batch(res: dict[str, Any], losses: dict[str, float], agent, episode: int, files: RunFiles) -> None:
    """:class:`RunFailure` (naming the last good checkpoint) for a non-finite loss, image,
    command, network weight or optimiser state."""
    for name, value in losses.items():
        if not math.isfinite(value) and agent.counters[name.replace("_loss", "_steps")] > 0:
            raise RunFailure(f"training diverged: {name.replace('_', ' ')} is {value} at episode {episode}; "
                             f"{files.last_good()} (try a lower agent.dynamics_lr / agent.policy_lr)")
    if not _finite(res["images"]) or not _finite(res["dm_coeffs"]):
        raise RunFailure(f"the simulation gave non-finite images or commands at episode {episode}; {files.last_good()}")
    if not _finite(agent.state_dict(include_replay=False)):
        raise RunFailure(f"training diverged: a network weight or optimiser state is NaN or inf after episode "
                         f"{episode}; {files.last_good()} (try a lower agent.dynamics_lr / agent.policy_lr)")


def _log_rows(res: dict[str, Any], episodes: list[int], phase: str, losses: dict[str, float], agent,
              train_s: float, state: TrainState) -> list[dict[str, Any]]:
    """One log row per episode of the batch (times: the episode's share of the batch)."""
    n = len(episodes)
    rows = []
    for i, k in enumerate(episodes):
        state.frames += int(res["strehl"].shape[1] - 1)
        rows.append({"episode": k, "frames": state.frames, "phase": phase,
                     "mean_strehl": float(res["strehl"][i, 1:].mean()), "mean_reward": float(res["reward"][i, 1:].mean()),
                     "mean_residual_rms_nm": float(res["residual_rms"][i, 1:].mean() * 1e9), **losses,
                     "wall_time_s": 0.0, "episode_sim_s": res["timing"]["simulation_s"] / n,
                     "episode_agent_s": res["timing"]["agent_s"] / n, "episode_train_s": train_s / n,
                     "episode_io_s": 0.0, "episode_dynamics_s": agent.last_update_s["dynamics_s"] / n,
                     "episode_policy_s": agent.last_update_s["policy_s"] / n})
    return rows


def run(cfg: DictConfig, run_dir: Optional[Path] = None) -> Path:
    """Train the agent of ``cfg`` (must be ``agent=po4ncpa``); returns the run directory
    (:func:`output_dir`; ``run_dir``: where it goes when neither ``resume`` nor ``train.run_dir``
    names one and no Hydra job runs)."""
    validate(cfg, AGENT_CHECKS)
    check_memory(cfg, int(cfg.train.num_envs), "train.num_envs")  # again on the node a launcher chose
    console_logging(LOG)
    if OmegaConf.select(cfg, "train.tensorboard", default=False):
        summary_writer_class()  # installed, or one line before anything is built
    if cfg.agent.name != "po4ncpa":
        raise ConfigError(f"agent={cfg.agent.name} does not learn: po4ncpa train needs agent=po4ncpa "
                          "(baselines are run by po4ncpa evaluate)")
    run_dir = output_dir(cfg, run_dir)
    resume = _load_resume(cfg, run_dir)
    if resume is None and cfg.get("init"):
        init_checkpoint(Path(str(cfg.init)), str(cfg.train.init_checkpoint))  # before anything is built
    run_dir.mkdir(parents=True, exist_ok=True)
    with closing(lock_run_dir(run_dir)):  # held until run() ends (or the process dies)
        return _train(cfg, run_dir, resume)


def _train(cfg: DictConfig, run_dir: Path, resume: Optional[dict[str, Any]]) -> Path:
    tc = cfg.train
    device = resolve_device(str(cfg.device))
    if tc.torch_threads is not None:
        torch.set_num_threads(int(tc.torch_threads))
    seed = int(cfg.seed)
    torch.manual_seed(seed)

    # Build: simulation, agent, files; the state of an earlier session if resuming.
    t_start = time.perf_counter()
    sim = Simulator(cfg, num_envs=int(tc.num_envs))
    agent = make_agent(cfg.agent, AgentSpec.from_simulator(sim), device=device, seed=seed)
    if resume is not None:
        state = _restore(agent, resume, checkpoint_dir(run_dir) / LATEST)
        LOG.info(f"po4ncpa train: resuming {run_dir} at episode {state.episode} of {int(tc.episodes)}")
    else:
        state = TrainState()
        if cfg.get("init"):
            origin = initialise_from(agent, Path(str(cfg.init)), str(tc.init_checkpoint), bool(tc.init_replay),
                                     int(cfg.sim.episode_steps) + 1)
            write_json_atomic(run_dir / "init.json", origin)
            LOG.info(f"po4ncpa train: fine-tuning from {origin['checkpoint']} (trained {origin['episodes_seen']} "
                     f"episodes; replay {'kept' if origin['replay'] else 'empty'})")
        else:
            agent.set_action_scale(estimate_mode_std(sim.optics, sim.ncpa_spec, int(cfg.agent.action_scale_screens), seed))
    remove_stale_files(run_dir, state.files)
    files = RunFiles(run_dir, cfg, sim.optics, first_episode=state.episode)
    with closing(files):
        return _loop(cfg, run_dir, sim, agent, files, state, t_start)


def _loop(cfg: DictConfig, run_dir: Path, sim: Simulator, agent, files: RunFiles, state: TrainState,
          t_start: float) -> Path:
    """The training loop of :func:`_train`, from ``state`` on (``t_start``: when the build began)."""
    tc, seed = cfg.train, int(cfg.seed)
    agent.explore = True
    elapsed0 = state.elapsed_s  # wall time of earlier sessions; this session's setup counts in the budget too

    def elapsed() -> float:
        return elapsed0 + time.perf_counter() - t_start

    budget_s = None if tc.max_minutes is None else 60.0 * float(tc.max_minutes)
    n_env, episodes, val_every = int(tc.num_envs), int(tc.episodes), int(tc.validate_every)
    # best.pt: the highest validation Strehl, or under the dark-hole reward the highest reward.
    score_key = "val_reward" if sim.reward_mask is not None else "val_strehl"
    chunk_s = 0.0  # wall time of the last batch of episodes: the budget is not overrun by one more
    last_plot = state.episode
    progress = Progress(str(tc.progress), episodes, state.episode, int(tc.progress_every))
    with closing(progress):
        while state.episode < episodes and (budget_s is None or elapsed() + chunk_s < budget_s):
            # 1. Run a batch of episodes, then learn from them.
            ks = list(range(state.episode, min(state.episode + n_env, episodes)))
            phase = "warmup" if agent.in_warmup else ("explore" if agent.exploration_std() > 0 else "policy")
            t0 = time.perf_counter()
            res = run_episodes(sim, agent, seed, ks)
            t1 = time.perf_counter()
            agent.add_episodes(res["images"], res.get("commands", res["dm_coeffs"]))  # its own commands
            losses = agent.update(len(ks))
            t2 = time.perf_counter()
            _check_batch(res, losses, agent, ks[-1], files)
            rows = _log_rows(res, ks, phase, losses, agent, t2 - t1, state)
            state.log.extend(rows)
            state.pending.extend(to_storage(res, "po4ncpa", seed))
            state.episode = ks[-1] + 1
            chunk_s = time.perf_counter() - t0
            done = state.episode >= episodes or (budget_s is not None and elapsed() + chunk_s >= budget_s)

            # 2. Score the policy: on the validation screens, or (validate_every=0) training episodes.
            score = None
            if val_every and (crossed(state.episode, val_every, len(ks)) or done):
                val = validation_run(sim, agent, seed, int(tc.validate_episodes))
                rows[-1].update(val)
                if phase != "warmup":
                    score = val[score_key]
            elif not val_every:
                post = [r[score_key.replace("val_", "mean_")] for r in state.log if r["phase"] != "warmup"]
                if len(post) >= int(tc.best_window):
                    score = float(np.mean(post[-int(tc.best_window):]))

            # 3. Save: episode chunk, best and latest checkpoints, log, curve.
            t3 = time.perf_counter()
            files.episodes(state, force=done)
            if score is not None and score > state.best_score:
                state.best_score = score
                files.best(agent, state, elapsed())
            if crossed(state.episode, int(tc.checkpoint_every), len(ks)) or done:
                files.latest(agent, state, elapsed())
            for row in rows:
                row["episode_io_s"] = (time.perf_counter() - t3) / len(ks)
                row["wall_time_s"] = elapsed()
            files.log(state, rows)
            files.calibration(agent)
            if state.episode - last_plot >= int(tc.plot_every) or done:
                files.curve(state)
                last_plot = state.episode
            progress.update(len(ks), rows[-1])
    if not state.log:
        raise UserError("no episode ran: the budget was spent before the first episode (raise train.max_minutes)")
    best = files.ckpt_dir / BEST if (files.ckpt_dir / BEST).is_file() else None
    LOG.info(f"po4ncpa train: {state.episode} episodes ({state.frames} frames) in {elapsed():.0f} s; "
             f"last Strehl {state.log[-1]['mean_strehl']:.4f}; run written to {run_dir}"
             + (f" (best checkpoint {best})" if best else ""))
    return run_dir
