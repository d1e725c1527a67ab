"""``po4ncpa train``: train PO4NCPA by interacting with the simulation.

The run directory (Hydra's output directory, ``outputs/train/<coronagraph>_<ncpa>/<time>``, or
``train.run_dir``) receives::

    .po4ncpa-run              the claim: a training writes only into a folder it claims (io/run_dir.py)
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
``train.*``, ``device`` and ``resume``; checked when the run starts and, before Hydra writes
anything into the directory, by the CLI; :mod:`po4ncpa_cli.io.resume`). On (re)start, temporary files of a
killed process and episode files written after the checkpoint are removed (they are written
again). A lock (``<run>/train.lock``) keeps a second ``po4ncpa train`` out of a directory in use.

This module reads build -> start state -> loop: how the run starts (new, resumed, fine-tuned
with ``init=``) is decided by :func:`po4ncpa_cli.io.run_start.find_start`, what it writes is
:class:`po4ncpa_cli.io.run_files.RunFiles`'s, the settings are :class:`~po4ncpa_cli.config.sections.TrainSpec`.

Failures: a non-finite loss, network weight or image stops the run before anything of that
episode is saved (:class:`~po4ncpa_cli.errors.RunFailure`, exit 1, naming the last good checkpoint).
"""

from __future__ import annotations

import math
import sys
import time
import logging
from contextlib import closing
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
from omegaconf import DictConfig

from ..agents import AgentSpec, make_agent
from ..agents.settings import AGENT_CHECKS
from ..config import validate
from ..config.budget import check_memory
from ..config.sections import TrainSpec
from ..devices import resolve_device
from ..errors import ConfigError, RunFailure, UserError, console_logging
from ..io.resume import lock_run_dir
from ..io.run_dir import check_claimable, claim
from ..io.run_files import RunFiles, TrainState
from ..io.run_start import RunStart, find_start
from ..io.tensorboard import summary_writer_class
from ..io.train_log import batch_rows
from ..metrics import NM, modal_errors, rmse_statistics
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


# ------------------------------------------------------------------------------------------------
# The training: build, start state, loop
# ------------------------------------------------------------------------------------------------
def run(cfg: DictConfig, run_dir: Optional[Path] = None) -> Path:
    """Train the agent of ``cfg`` (must be ``agent=po4ncpa``); returns the run directory
    (:func:`po4ncpa_cli.io.run_start.output_dir`; ``run_dir``: where it goes when neither
    ``resume`` nor ``train.run_dir`` names one and no Hydra job runs)."""
    validate(cfg, AGENT_CHECKS)
    tc = TrainSpec.from_config(cfg.train, "train")
    check_memory(cfg, tc.num_envs, "train.num_envs")  # again on the node a launcher chose
    console_logging(LOG)
    if tc.tensorboard:
        summary_writer_class()  # installed, or one line before anything is built
    if cfg.agent.name != "po4ncpa":
        raise ConfigError(f"agent={cfg.agent.name} does not learn: po4ncpa train needs agent=po4ncpa_optical "
                          "(the default) or another PO4NCPA agent (po4ncpa, po4ncpa_svc, po4ncpa_paper); baselines "
                          "are run by po4ncpa evaluate")
    start = find_start(cfg, tc, run_dir)  # resumed, fine-tuned or new: decided before anything is built
    check_claimable(start.run_dir)  # someone else's folder: one line before anything is written there
    start.run_dir.mkdir(parents=True, exist_ok=True)
    with closing(lock_run_dir(start.run_dir)):  # held until run() ends (or the process dies)
        claim(start.run_dir)
        return _train(cfg, tc, start)


def _train(cfg: DictConfig, tc: TrainSpec, start: RunStart) -> Path:
    """Build the simulation and the agent, give them the run's start state, and run the loop."""
    device = resolve_device(str(cfg.device))
    if tc.torch_threads is not None:
        torch.set_num_threads(tc.torch_threads)
    torch.manual_seed(start.seed)
    t_start = time.perf_counter()
    sim = Simulator(cfg, num_envs=tc.num_envs)
    agent = make_agent(cfg.agent, AgentSpec.from_simulator(sim), device=device, seed=start.seed)
    state = start.training_state(agent, sim, LOG.info)
    files = RunFiles(start.run_dir, cfg, tc, sim.optics, first_episode=state.episode)
    title = f"PO4NCPA training: {cfg.coronagraph.type} {cfg.ncpa.mode}, {cfg.dm.n_modes} modes, seed {start.seed}"
    with closing(files):
        elapsed_s = _loop(tc, start.seed, sim, agent, files, state, t_start, title)
    best = files.best_path if files.best_path.is_file() else None
    LOG.info(f"po4ncpa train: {state.episode} episodes ({state.frames} frames) in {elapsed_s:.0f} s; "
             f"last Strehl {state.log[-1]['mean_strehl']:.4f}; run written to {start.run_dir}"
             + (f" (best checkpoint {best})" if best else ""))
    return start.run_dir


def _loop(tc: TrainSpec, seed: int, sim: Simulator, agent, files: RunFiles, state: TrainState, t_start: float,
          title: str) -> float:
    """The training loop, from ``state`` on (``t_start``: when the build began); returns the run's
    wall time (seconds, all sessions). Each batch: run episodes and learn, score, save."""
    agent.explore = True
    elapsed0 = state.elapsed_s  # wall time of earlier sessions; this session's setup counts in the budget too

    def elapsed() -> float:
        return elapsed0 + time.perf_counter() - t_start

    # best.pt: the highest validation Strehl, or under the dark-hole reward the highest reward.
    score_key = "val_reward" if sim.reward_mask is not None else "val_strehl"
    chunk_s = 0.0  # wall time of the last batch of episodes: the budget is not overrun by one more
    last_plot = state.episode
    progress = Progress(tc.progress, tc.episodes, state.episode, tc.progress_every)
    with closing(progress):
        while state.episode < tc.episodes and (tc.budget_s is None or elapsed() + chunk_s < tc.budget_s):
            t0 = time.perf_counter()
            ks, phase, rows = _learn_batch(tc, seed, sim, agent, files, state)
            chunk_s = time.perf_counter() - t0
            done = state.episode >= tc.episodes or (tc.budget_s is not None and elapsed() + chunk_s >= tc.budget_s)
            score = _score(tc, seed, sim, agent, state, rows, phase, score_key, len(ks), done)
            # Save: episode chunk, best and latest checkpoints, log, curve.
            t3 = time.perf_counter()
            files.write_episodes(state, force=done)
            if score is not None and score > state.best_score:
                state.best_score = score
                files.save_best(agent, state, elapsed())
            if crossed(state.episode, tc.checkpoint_every, len(ks)) or done:
                files.save_latest(agent, state, elapsed())
            for row in rows:
                row["episode_io_s"] = (time.perf_counter() - t3) / len(ks)
                row["wall_time_s"] = elapsed()
            files.write_log(state, rows)
            files.write_calibration(agent)
            if state.episode - last_plot >= tc.plot_every or done:
                figure_training_curve(state.log, files.curve_path, title)
                last_plot = state.episode
            progress.update(len(ks), rows[-1])
    if not state.log:
        raise UserError("no episode ran: the budget was spent before the first episode (raise train.max_minutes)")
    return elapsed()


# ------------------------------------------------------------------------------------------------
# One batch: learn, check, score
# ------------------------------------------------------------------------------------------------
def _learn_batch(tc: TrainSpec, seed: int, sim: Simulator, agent, files: RunFiles, state: TrainState):
    """Run the next batch of episodes and learn from them; their log rows and episodes go into
    ``state``. Returns ``(episode indices, phase, the batch's log rows)``."""
    ks = list(range(state.episode, min(state.episode + tc.num_envs, tc.episodes)))
    phase = "warmup" if agent.in_warmup else ("explore" if agent.exploration_std() > 0 else "policy")
    res = run_episodes(sim, agent, seed, ks)
    t1 = time.perf_counter()
    agent.add_episodes(res["images"], res.get("commands", res["dm_coeffs"]))  # its own commands
    losses = agent.update(len(ks))
    t2 = time.perf_counter()
    _check_batch(res, losses, agent, ks[-1], files)
    rows = batch_rows(res, ks, phase, losses, agent.last_update_s, t2 - t1, state.frames)
    state.frames = rows[-1]["frames"]
    state.log.extend(rows)
    state.pending.extend(to_storage(res, "po4ncpa", seed))
    state.episode = ks[-1] + 1
    return ks, phase, rows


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


def _score(tc: TrainSpec, seed: int, sim: Simulator, agent, state: TrainState, rows: list[dict[str, Any]],
           phase: str, score_key: str, n_new: int, done: bool) -> Optional[float]:
    """The policy's score after a batch (None: not scored): on the validation screens (their
    figures go into the batch's last row), or (``validate_every=0``) the mean over the last
    ``best_window`` post-warm-up training episodes."""
    if tc.validate_every and (crossed(state.episode, tc.validate_every, n_new) or done):
        val = validation_run(sim, agent, seed, tc.validate_episodes)
        rows[-1].update(val)
        return val[score_key] if phase != "warmup" else None
    if not tc.validate_every:
        post = [r[score_key.replace("val_", "mean_")] for r in state.log if r["phase"] != "warmup"]
        if len(post) >= tc.best_window:
            return float(np.mean(post[-tc.best_window:]))
    return None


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


def crossed(count: int, every: int, n_new: int) -> bool:
    """The last ``n_new`` episodes took the episode count to ``count``, past a multiple of ``every``."""
    return count // every > (count - n_new) // every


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
