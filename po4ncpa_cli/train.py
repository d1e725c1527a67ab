"""``po4ncpa train``: train PO4NCPA by interacting with the simulation.

The run directory (Hydra's output directory, ``outputs/train/<coronagraph>_<ncpa>/<time>``, or
``train.run_dir``) receives::

    .hydra/                   resolved config and overrides (written by Hydra)
    checkpoints/latest.pt     everything to resume (see po4ncpa_cli.checkpoint)
    checkpoints/best.pt       networks of the best smoothed training Strehl so far
    train_log.csv             one row per episode (columns: LOG_COLUMNS)
    training_curve.png        Strehl, residual RMS and losses against episode, redrawn as it runs
    episodes/train_<first>-<last>.h5   training episodes (po4ncpa_cli.storage layout); the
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
directory, by the CLI). On (re)start, temporary files of a killed
process and episode files written after the checkpoint are removed (they are written again).
A lock (``<run>/train.lock``) keeps a second ``po4ncpa train`` out of a directory in use.

Failures: a non-finite loss, network weight or image stops the run before anything of that
episode is saved (:class:`~po4ncpa_cli.cli.RunFailure`, exit 1, naming the last good checkpoint).
"""

from __future__ import annotations

import csv
import fcntl
import io
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from .agents import AgentSpec, make_agent
from .agents.po4ncpa import AGENT_CHECKS, estimate_mode_std
from .agents.rollout import run_episodes, summarize, to_storage
from .checkpoint import BEST, LATEST, MALFORMED, CheckpointError, checkpoint_dir, load_checkpoint, save_checkpoint
from .cli import RunFailure, UserError, check_resume_dir
from .config import ConfigError, config_differences, first_line, other_run_message, to_yaml, validate
from .devices import resolve_device
from .metrics import NM, modal_errors, rmse_statistics
from .sim import Simulator
from .storage import atomic_path, run_metadata, write_episodes, write_text_atomic

LOG_COLUMNS = ("episode", "frames", "phase", "mean_strehl", "mean_reward", "mean_residual_rms_nm", "dynamics_loss",
               "policy_loss", "wall_time_s", "episode_sim_s", "episode_agent_s", "episode_train_s", "episode_io_s",
               "episode_dynamics_s", "episode_policy_s", "val_strehl", "val_modal_rmse_nm")

#: First episode index of the validation screens (of the run's seed): disjoint from training
#: (0, 1, ...) and from ``po4ncpa evaluate`` (``eval.first_episode``, 100000).
VALIDATION_FIRST_EPISODE = 90000


def resume_target(cfg: DictConfig) -> Optional[str]:
    """The directory ``resume=`` (or ``train.resume=``) names, or None."""
    value = cfg.get("resume") or cfg.train.get("resume")
    return None if value in (None, "") else str(value)


def output_dir(cfg: DictConfig) -> Path:
    """The run directory: ``resume`` if resuming, else ``train.run_dir``, else Hydra's."""
    if resume_target(cfg):
        return Path(resume_target(cfg)).expanduser().absolute()
    if cfg.train.get("run_dir"):
        return Path(str(cfg.train.run_dir))
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:
        raise UserError("no run directory: set train.run_dir=<dir> when calling po4ncpa_cli.train.run outside Hydra") from None


# ------------------------------------------------------------------------------------------------
# Resuming
# ------------------------------------------------------------------------------------------------
def check_same_run(payload: dict[str, Any], cfg: DictConfig, run_dir: Path) -> None:
    """:class:`ConfigError` (one line) unless ``cfg`` is the config the checkpoint was trained with."""
    try:
        saved = OmegaConf.create(payload["config_yaml"])
    except Exception as exc:  # a checkpoint whose config does not parse
        raise CheckpointError(f"{checkpoint_dir(run_dir) / LATEST}: unreadable config in checkpoint "
                              f"({first_line(exc)})") from None
    diff = config_differences(saved, cfg)
    if diff:
        raise ConfigError(other_run_message(run_dir, diff))


def lock_run_dir(run_dir: Path):
    """Hold ``<run>/train.lock`` for the life of the process (released by the OS, even on SIGKILL)."""
    fh = open(run_dir / "train.lock", "a+")
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.seek(0)
        owner = fh.read().strip() or "another process"
        fh.close()
        raise UserError(f"{run_dir} is in use by another po4ncpa train ({owner}); wait for it or use another directory") from None
    fh.seek(0)
    fh.truncate()
    fh.write(f"pid {os.getpid()}\n")
    fh.flush()
    return fh


def remove_stale_files(run_dir: Path, keep_episode_files: list[str]) -> list[Path]:
    """Temporary files of a killed writer, and episode files the checkpoint does not list (written
    after it, so written again by the resumed run); returns what was removed."""
    removed = []
    for folder in (run_dir, checkpoint_dir(run_dir), run_dir / "episodes"):
        removed += [p for p in folder.glob("*.tmp-*") if p.is_file()]
    removed += [p for p in (run_dir / "episodes").glob("train_*.h5") if p.name not in keep_episode_files]
    for p in removed:
        p.unlink(missing_ok=True)
    return removed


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
# Files of the run
# ------------------------------------------------------------------------------------------------
def write_log(path: Path, rows: list[dict[str, Any]]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=LOG_COLUMNS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    write_text_atomic(path, buf.getvalue())


def write_curve(path: Path, rows: list[dict[str, Any]], title: str) -> None:
    """Training curve PNG (written atomically): Strehl and residual RMS, and the two losses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = np.array([r["episode"] for r in rows])
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    axes[0].plot(ep, [r["mean_strehl"] for r in rows], lw=0.8, label="training episode")
    val = [(r["episode"], r["val_strehl"]) for r in rows if r.get("val_strehl") is not None]
    if val:
        axes[0].plot(*zip(*val), "o-", ms=3, lw=1, label="validation (no exploration)")
        axes[0].legend(fontsize=8)
    axes[0].set_ylabel("mean Strehl")
    axes[1].plot(ep, [r["mean_residual_rms_nm"] for r in rows], lw=0.8)
    axes[1].set_ylabel("mean residual RMS (nm)")
    axes[1].set_yscale("log")
    for key, label in (("dynamics_loss", "dynamics"), ("policy_loss", "policy")):
        vals = np.array([r[key] for r in rows], dtype=float)
        ok = np.isfinite(vals) & (vals > 0)
        axes[2].plot(ep[ok], vals[ok], lw=0.8, label=label)
    axes[2].set_yscale("log")
    axes[2].set_ylabel("loss per sample")
    axes[2].legend()
    warm = [r["episode"] for r in rows if r["phase"] == "warmup"]
    for ax in axes:
        ax.set_xlabel("episode")
        if warm:
            ax.axvspan(min(warm) - 0.5, max(warm) + 0.5, color="0.9", zorder=0)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


def validation_run(sim: Simulator, agent, seed: int, n_episodes: int, skip: int = 3) -> dict[str, float]:
    """The policy without exploration on the validation screens: mean Strehl and median modal
    RMSE (nm) over frames ``skip + 1 .. T``. Leaves the agent's training state as it was."""
    explore, agent.explore = agent.explore, False
    try:
        res = run_episodes(sim, agent, seed, range(VALIDATION_FIRST_EPISODE, VALIDATION_FIRST_EPISODE + n_episodes),
                           keep_images=False)
    finally:
        agent.explore = explore
    rmse = rmse_statistics(modal_errors(res["ncpa_coeffs"], res["dm_coeffs"]), skip + 1)["median"]
    return {"val_strehl": summarize(res, skip=skip)["strehl"], "val_modal_rmse_nm": rmse * NM}


def _episodes_to_tensors(episodes: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: (torch.from_numpy(np.ascontiguousarray(v)) if isinstance(v, np.ndarray) else v) for k, v in ep.items()}
            for ep in episodes]


def _episodes_from_tensors(episodes: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: (v.numpy() if isinstance(v, torch.Tensor) else v) for k, v in ep.items()} for ep in episodes]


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
        elif self.mode == "lines" and (row["episode"] + 1) // self.every > (row["episode"] + 1 - n) // self.every:
            print(f"po4ncpa train: episode {row['episode'] + 1} ({row['frames']} frames, {row['wall_time_s']:.0f} s): {text}",
                  file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# ------------------------------------------------------------------------------------------------
# The training loop
# ------------------------------------------------------------------------------------------------
def run(cfg: DictConfig) -> Path:
    """Train the agent of ``cfg`` (must be ``agent=po4ncpa``); returns the run directory."""
    validate(cfg, AGENT_CHECKS)
    if cfg.agent.name != "po4ncpa":
        raise ConfigError(f"agent={cfg.agent.name} does not learn: po4ncpa train needs agent=po4ncpa "
                          "(baselines are run by po4ncpa evaluate)")
    tc = cfg.train
    run_dir = output_dir(cfg)
    latest_path = checkpoint_dir(run_dir) / LATEST
    if resume_target(cfg):
        check_resume_dir(run_dir, str(run_dir))
    resume: Optional[dict[str, Any]] = None
    if latest_path.is_file():  # resume=<dir>, or relaunched into a run directory (SLURM requeue)
        resume = load_checkpoint(latest_path)
        check_same_run(resume, cfg, run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = lock_run_dir(run_dir)  # held until run() ends (or the process dies)
    device = resolve_device(str(cfg.device))
    if tc.torch_threads is not None:
        torch.set_num_threads(int(tc.torch_threads))
    seed = int(cfg.seed)
    torch.manual_seed(seed)

    t_start = time.perf_counter()
    sim = Simulator(cfg, num_envs=int(tc.num_envs))
    spec = AgentSpec.from_simulator(sim)
    agent = make_agent(cfg.agent, spec, device=device, seed=seed)
    config_yaml = to_yaml(cfg)
    state: dict[str, Any] = {"episode": 0, "frames": 0, "best_score": -math.inf, "elapsed_s": 0.0, "log": [],
                             "pending": [], "files": []}
    if resume is not None:
        try:
            agent.load_state_dict(resume["agent"])
            t = resume["trainer"]
            state = {"episode": int(t["episode"]), "frames": int(t["frames"]), "best_score": float(t["best_score"]),
                     "elapsed_s": float(t["elapsed_s"]), "log": [dict(r) for r in t["log"]],
                     "pending": _episodes_from_tensors(list(t["pending"])), "files": [str(f) for f in t["files"]]}
            torch.set_rng_state(resume["rng"]["torch"])
        except MALFORMED as exc:
            raise CheckpointError(f"{latest_path}: checkpoint does not fit this configuration or is incomplete "
                                  f"({first_line(exc)[:200]})") from None
        print(f"po4ncpa train: resuming {run_dir} at episode {state['episode']} of {int(tc.episodes)}", flush=True)
    else:
        agent.set_action_scale(estimate_mode_std(sim.optics, cfg, int(cfg.agent.action_scale_screens), seed))
    remove_stale_files(run_dir, state["files"])
    agent.explore = True
    elapsed0 = state["elapsed_s"]  # wall time of earlier sessions; this session's setup counts in the budget too

    ckpt_dir = checkpoint_dir(run_dir)
    episodes_dir = run_dir / "episodes"
    attrs = run_metadata(cfg)
    attrs["kind"] = "training"
    title = f"PO4NCPA training: {cfg.coronagraph.type} {cfg.ncpa.mode}, {cfg.dm.n_modes} modes, seed {seed}"

    def flush_episodes() -> None:
        if not state["pending"] or int(tc.keep_episode_files) == 0:
            state["pending"] = []
            return
        first, last = state["pending"][0]["episode"], state["pending"][-1]["episode"]
        name = f"train_{first:06d}-{last:06d}.h5"
        write_episodes(episodes_dir / name, state["pending"], attrs)
        state["files"] = [f for f in state["files"] if f != name] + [name]
        while len(state["files"]) > int(tc.keep_episode_files):
            (episodes_dir / state["files"].pop(0)).unlink(missing_ok=True)
        state["pending"] = []

    def trainer_state(full: bool) -> dict[str, Any]:
        out = {"episode": state["episode"], "frames": state["frames"], "best_score": state["best_score"],
               "elapsed_s": elapsed(), "log": state["log"], "files": state["files"]}
        out["pending"] = _episodes_to_tensors(state["pending"]) if full else []
        return out

    def elapsed() -> float:
        return elapsed0 + time.perf_counter() - t_start

    def last_good() -> str:
        if not (ckpt_dir / LATEST).is_file():
            return "nothing was saved (no checkpoint yet)"
        return f"nothing of it was saved; the last good checkpoint is {ckpt_dir / LATEST}"

    def check_agent_finite(episode: int) -> None:
        """:class:`RunFailure` if a network weight or optimiser state became NaN or inf."""
        if not _finite(agent.state_dict(include_replay=False)):
            raise RunFailure(f"training diverged: a network weight or optimiser state is NaN or inf after episode "
                             f"{episode}; {last_good()} (try a lower agent.dynamics_lr / agent.policy_lr)")

    budget_s = None if tc.max_minutes is None else 60.0 * float(tc.max_minutes)
    progress = Progress(str(tc.progress), int(tc.episodes), state["episode"], int(tc.progress_every))
    n_env = int(tc.num_envs)
    last_plot = state["episode"]
    chunk_s = 0.0  # wall time of the last batch of episodes: the budget is not overrun by one more

    def crossed(every: int, n_new: int) -> bool:
        """The last ``n_new`` episodes took the count past a multiple of ``every``."""
        return state["episode"] // every > (state["episode"] - n_new) // every

    def budget_left() -> bool:
        return budget_s is None or elapsed() + chunk_s < budget_s

    try:
        while state["episode"] < int(tc.episodes) and budget_left():
            ks = list(range(state["episode"], min(state["episode"] + n_env, int(tc.episodes))))
            phase = "warmup" if agent.in_warmup else ("explore" if agent.exploration_std() > 0 else "policy")
            t0 = time.perf_counter()
            res = run_episodes(sim, agent, seed, ks)
            t1 = time.perf_counter()
            agent.add_episodes(res["images"], res["dm_coeffs"])
            losses = agent.update(len(ks))
            t2 = time.perf_counter()
            for name, value in losses.items():
                if not math.isfinite(value) and agent.counters[name.replace("_loss", "_steps")] > 0:
                    raise RunFailure(f"training diverged: {name.replace('_', ' ')} is {value} at episode {ks[-1]}; "
                                     f"{last_good()} (try a lower agent.dynamics_lr / agent.policy_lr)")
            if not _finite(res["images"]) or not _finite(res["dm_coeffs"]):
                raise RunFailure(f"the simulation gave non-finite images or commands at episode {ks[-1]}; {last_good()}")
            check_agent_finite(ks[-1])
            for i, k in enumerate(ks):
                state["frames"] += int(res["strehl"].shape[1] - 1)
                row = {"episode": k, "frames": state["frames"], "phase": phase,
                       "mean_strehl": float(res["strehl"][i, 1:].mean()), "mean_reward": float(res["reward"][i, 1:].mean()),
                       "mean_residual_rms_nm": float(res["residual_rms"][i, 1:].mean() * 1e9), **losses,
                       "wall_time_s": 0.0, "episode_sim_s": res["timing"]["simulation_s"] / len(ks),
                       "episode_agent_s": res["timing"]["agent_s"] / len(ks), "episode_train_s": (t2 - t1) / len(ks),
                       "episode_io_s": 0.0, "episode_dynamics_s": agent.last_update_s["dynamics_s"] / len(ks),
                       "episode_policy_s": agent.last_update_s["policy_s"] / len(ks)}
                state["log"].append(row)
            state["pending"].extend(to_storage(res, "po4ncpa", seed))
            state["episode"] = ks[-1] + 1
            chunk_s = time.perf_counter() - t0
            done = state["episode"] >= int(tc.episodes) or not budget_left()

            val_every = int(tc.validate_every)
            score = None
            if val_every and (crossed(val_every, len(ks)) or done):
                val = validation_run(sim, agent, seed, int(tc.validate_episodes))
                state["log"][-1].update(val)
                if phase != "warmup":
                    score = val["val_strehl"]
            elif not val_every:
                post = [r["mean_strehl"] for r in state["log"] if r["phase"] != "warmup"]
                if len(post) >= int(tc.best_window):
                    score = float(np.mean(post[-int(tc.best_window):]))
            # Files: HDF5 chunk, best and latest checkpoints, log, curve.
            t3 = time.perf_counter()
            if len(state["pending"]) >= int(tc.episodes_per_file) or done:
                flush_episodes()
            if score is not None:
                if score > state["best_score"]:
                    state["best_score"] = score
                    save_checkpoint(ckpt_dir / BEST, "best", config_yaml,
                                    agent.state_dict(include_replay=False, include_optimizers=False),
                                    trainer_state(full=False))
            if crossed(int(tc.checkpoint_every), len(ks)) or done:
                save_checkpoint(ckpt_dir / LATEST, "latest", config_yaml, agent.state_dict(), trainer_state(full=True))
            for row in state["log"][-len(ks):]:
                row["episode_io_s"] = (time.perf_counter() - t3) / len(ks)
                row["wall_time_s"] = elapsed()
            write_log(run_dir / "train_log.csv", state["log"])
            if state["episode"] - last_plot >= int(tc.plot_every) or done:
                write_curve(run_dir / "training_curve.png", state["log"], title)
                last_plot = state["episode"]
            progress.update(len(ks), state["log"][-1])
    finally:
        progress.close()
        lock.close()  # run() may be called again in this process (tests, scripts) on the same directory
    if not state["log"]:
        raise UserError("no episode ran: the budget was spent before the first episode (raise train.max_minutes)")
    last = state["log"][-1]
    best = ckpt_dir / BEST if (ckpt_dir / BEST).is_file() else None
    print(f"po4ncpa train: {state['episode']} episodes ({state['frames']} frames) in {elapsed():.0f} s; "
          f"last Strehl {last['mean_strehl']:.4f}; run written to {run_dir}"
          + (f" (best checkpoint {best})" if best else ""), flush=True)
    return run_dir
