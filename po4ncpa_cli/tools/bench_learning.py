"""``make bench-learning``: train PO4NCPA on a budget, then compare it with the baselines.

    python -m po4ncpa_cli.tools.bench_learning [--episodes N] [--minutes M] [--eval-episodes 40] [overrides ...]
    python -m po4ncpa_cli.tools.bench_learning --run <run dir> [--eval-episodes 40]   # evaluate only

Training is ``po4ncpa train`` (:func:`po4ncpa_cli.commands.train.run`) into
``outputs/bench-learning/<coronagraph>_<ncpa>/<time>/`` (or ``--out``). The budget is
``--episodes`` (the same screens and the same number of episodes for every variant, whatever the
machine's load: use it to compare variants) or ``--minutes`` of wall time, whichever ends first.
Evaluation is ``po4ncpa evaluate`` (:mod:`po4ncpa_cli.evaluation`, into ``<run>/eval/<time>/``)
of the trained policy (the latest checkpoint by default: the final policy, without exploration)
and the three baselines on the same ``--eval-episodes`` screens of seed ``--eval-seed``
(episodes 0, 1, ...; independent of the training screens) with the same photon-noise seeds,
episodes of ``--eval-steps`` commands. It prints, over the kept frames ``t >= 3`` of every
episode (:data:`po4ncpa_cli.runner.FIRST_KEPT_FRAME`; the paper drops the first three steps):

* the Strehl of the time-averaged PSF and the median modal RMSE (nm, the controlled modes), the
  very figures ``po4ncpa evaluate`` reports for the same run and screens;
* the mean residual RMS (nm, whole residual) and the modal residual of each mode class
  (tip/tilt, other odd radial orders, even radial orders; :func:`po4ncpa_cli.metrics.mode_class_rms`);
* the share of PO4NCPA's commands on its clip (``agent.max_command`` action-scale units or the DM's
  stroke, whichever is smaller; the stroke alone with ``agent.max_command: null``);
* the training wall time per episode, split into simulation, acting, dynamics training, policy
  training and I/O (mean over the run, from ``train_log.csv``).

The table is also written to ``bench_learning.json`` in the run.
"""

from __future__ import annotations

import argparse
import sys
from datetime import datetime
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..agents.settings import Po4ncpaSettings
from ..config import compose
from ..errors import ConfigError, UserError
from ..evaluation import evaluate_run as po4ncpa_evaluate
from ..evaluation import load_run_config
from ..io.checkpoint import load_checkpoint
from ..io.run_dir import checkpoint_path, read_config
from ..io.storage import read_episodes
from ..io.files import write_json_atomic
from ..io.train_log import read_csv_columns
from ..metrics import NM, mode_class_rms, modal_errors, retained
from ..runner import FIRST_KEPT_FRAME

#: Commands per evaluation episode with dynamic NCPA (10x a training episode: a drift shows).
DYNAMIC_EVAL_STEPS = 200
#: Columns of train_log.csv summed into the wall time per episode, with their labels.
TIME_COLUMNS = (("episode_sim_s", "simulation"), ("episode_agent_s", "acting"), ("episode_dynamics_s", "dynamics"),
                ("episode_policy_s", "policy"), ("episode_io_s", "I/O"))


def controller_row(summary_row: dict, episodes: list[dict], noll, max_command_m: Optional[np.ndarray] = None) -> dict:
    """Figures of one controller: its ``summary.json`` row and its episodes, over the kept frames."""
    d = FIRST_KEPT_FRAME
    dm = np.stack([e["dm_coeffs"] for e in episodes])
    err = modal_errors(np.stack([e["ncpa_coeffs"] for e in episodes]), dm)
    rms = retained(np.stack([e["residual_rms"] for e in episodes]), d) * NM
    row = {"strehl": summary_row["strehl_percent"] / 100, "modal_rmse_nm_median": summary_row["median_rmse_nm"],
           "residual_rms_nm": float(rms.mean()), "residual_rms_nm_median": float(np.median(rms)),
           **{f"{c}_rms_nm": v * NM for c, v in mode_class_rms(err, noll, d).items()}}
    if max_command_m is not None:
        row["clip_share"] = float(np.mean(np.abs(retained(dm, d)) >= max_command_m * (1 - 1e-6)))
    return row


def time_split(log_path: Path) -> dict[str, float]:
    """Mean seconds per training episode in each part (``TIME_COLUMNS``), from ``train_log.csv``."""
    cols = read_csv_columns(log_path)

    def mean(col: str) -> float:
        return float(np.nanmean(cols[col])) if col in cols else float("nan")

    out = {label: mean(col) for col, label in TIME_COLUMNS}
    if not np.isfinite(out["dynamics"]) and not np.isfinite(out["policy"]):  # a log from before the split
        del out["dynamics"], out["policy"]
        out["dynamics + policy"] = mean("episode_train_s")
    return out


def evaluate_run(run_dir: Path, episodes: int, seed: int, checkpoint: str = "latest", num_envs: Optional[int] = None,
                 engine: Optional[str] = None, steps: Optional[int] = None) -> dict:
    """``po4ncpa evaluate`` of the run's agent and the baselines on episodes ``0 .. episodes - 1``
    of seed ``seed`` (``checkpoint``: latest | best), each of ``steps`` commands (default: the training episodes' length;
    ``DYNAMIC_EVAL_STEPS`` for dynamic NCPA), frames ``t < FIRST_KEPT_FRAME`` left out; the
    figures of each controller (:func:`controller_row`) and of the training."""
    run_dir = Path(run_dir)
    run_cfg = load_run_config(run_dir)
    mode = str(run_cfg.ncpa.mode)
    if steps is None:
        steps = DYNAMIC_EVAL_STEPS if mode == "dynamic" else int(run_cfg.sim.episode_steps)
    overrides = [f"eval.{mode}.episodes={episodes}", f"eval.{mode}.steps={int(steps) + 1}",
                 f"eval.{mode}.discard={FIRST_KEPT_FRAME}", f"eval.seed={seed}", "eval.first_episode=0",
                 f"evaluate.checkpoint={checkpoint}", "evaluate.report=false",
                 "evaluate.progress_every_s=0"]
    overrides += [f"evaluate.batch_episodes={num_envs}"] if num_envs else []
    overrides += [f"evaluate.engine={engine}"] if engine else []
    eval_dir, summary = po4ncpa_evaluate(run_dir, overrides, log=lambda *a, **k: None)
    path = checkpoint_path(run_dir, checkpoint)
    payload = load_checkpoint(path)
    agent_cfg = read_config(payload["agent"]["agent_config_yaml"], f"{path} (its agent's config)", sections=())
    stroke_m = np.full(len(payload["agent"]["action_scale"]), float(run_cfg.dm.max_command_m))
    settings = Po4ncpaSettings.from_config(agent_cfg, "agent")
    clip_m = stroke_m if settings.clips_by_stroke_alone(mode == "static") else np.minimum(
        float(agent_cfg.max_command) * payload["agent"]["action_scale"].numpy(), stroke_m)
    noll = summary["noll_indices"]
    table = {}
    for name in summary["controller_order"]:
        eps, _ = read_episodes(eval_dir / summary["files"][name])
        table[name] = controller_row(summary["controllers"][name], eps, noll, clip_m if name == "po4ncpa" else None)
    trainer = payload["trainer"]
    log_path = run_dir / "train_log.csv"
    return {"run": str(run_dir), "eval_dir": str(eval_dir), "checkpoint": path.name, "eval_seed": seed,
            "eval_episodes": episodes, "eval_steps": int(steps), "eval_wall_s": float(summary["wall_time_s"]),
            "train_episodes": int(trainer.get("episode", 0)), "train_frames": int(trainer.get("frames", 0)),
            "train_wall_s": float(trainer.get("elapsed_s", 0.0)), "coronagraph": str(run_cfg.coronagraph.type),
            "ncpa": mode, "n_modes": int(run_cfg.dm.n_modes), "pupil_pixels": int(run_cfg.telescope.pupil_pixels),
            "noise": bool(run_cfg.camera.noise), "controllers": table,
            "train_time_per_episode_s": time_split(log_path) if log_path.is_file() else {},
            "po4ncpa_over_open_loop_rms": table["po4ncpa"]["residual_rms_nm"] / table["open_loop"]["residual_rms_nm"]}


def format_table(result: dict) -> str:
    lines = [f"bench-learning: {result['coronagraph']} {result['ncpa']}, {result['n_modes']} modes, "
             f"N={result['pupil_pixels']}, noise={'on' if result['noise'] else 'off'}; trained "
             f"{result['train_episodes']} episodes ({result['train_frames']} frames) in {result['train_wall_s'] / 60:.1f} min; "
             f"evaluated on {result['eval_episodes']} episodes of seed {result['eval_seed']}, "
             f"{result.get('eval_steps', '?')} commands (frames t >= {FIRST_KEPT_FRAME})",
             f"{'controller':<14} {'residual RMS':>12} {'Strehl':>10} {'modal RMSE':>10} {'tip/tilt':>9} {'odd':>7} "
             f"{'even':>7} {'on clip':>8}",
             f"{'':<14} {'(nm, mean)':>12} {'(mean PSF)':>10} {'(median)':>10} {'(nm)':>9} {'(nm)':>7} {'(nm)':>7}"]
    for name, row in result["controllers"].items():
        clip = f"{100 * row['clip_share']:7.1f}%" if "clip_share" in row else f"{'':>8}"
        lines.append(f"{name:<14} {row['residual_rms_nm']:>12.1f} {row['strehl']:>10.4f} {row['modal_rmse_nm_median']:>10.1f} "
                     f"{row['tip_tilt_rms_nm']:>9.1f} {row['odd_rms_nm']:>7.1f} {row['even_rms_nm']:>7.1f} {clip}")
    split = result.get("train_time_per_episode_s") or {}
    if split:
        total = sum(v for v in split.values() if np.isfinite(v))
        parts = ", ".join(f"{k} {1e3 * v:.0f}" for k, v in split.items() if np.isfinite(v))
        lines.append(f"training wall time per episode: {1e3 * total:.0f} ms ({parts} ms)")
    ratio = result["po4ncpa_over_open_loop_rms"]
    lines.append(f"po4ncpa / open loop residual RMS = {ratio:.3f} (bar: <= 0.5: {'PASS' if ratio <= 0.5 else 'FAIL'})")
    return "\n".join(lines)


def plot_curves(run_dirs: Sequence[Path], path: Path) -> Path:
    """Validation Strehl of each run against its training wall time (minutes) and against the
    episode, from ``train_log.csv``; one line per run, labelled by its directory name."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), sharey=True)
    for run in run_dirs:
        cols = read_csv_columns(Path(run) / "train_log.csv")
        if "val_strehl" not in cols:
            raise ConfigError(f"{run}: train_log.csv has no validation rows (train.validate_every=0?)")
        ok = np.isfinite(cols["val_strehl"])
        val = cols["val_strehl"][ok]
        axes[0].plot(cols["wall_time_s"][ok] / 60, val, "o-", ms=2.5, lw=1, label=Path(run).name)
        axes[1].plot(cols["episode"][ok] + 1, val, "o-", ms=2.5, lw=1, label=Path(run).name)
    axes[0].set_xlabel("training wall time (min)")
    axes[1].set_xlabel("training episodes")
    axes[0].set_ylabel(f"validation Strehl (mean, frames t >= {FIRST_KEPT_FRAME})")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m po4ncpa_cli.tools.bench_learning", description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=None,
                        help="training wall-time budget in minutes (default: 30 without --episodes, else none)")
    parser.add_argument("--episodes", type=int, default=None,
                        help="training budget in episodes: compare variants on the same screens and episode count")
    parser.add_argument("--out", type=Path, default=None, help="run directory (default outputs/bench-learning/...)")
    parser.add_argument("--eval-episodes", type=int, default=40, help="evaluation episodes (default 40)")
    parser.add_argument("--eval-seed", type=int, default=1000, help="seed of the evaluation screens (default 1000)")
    parser.add_argument("--eval-steps", type=int, default=None,
                        help=f"commands per evaluation episode (default: sim.episode_steps; {DYNAMIC_EVAL_STEPS} with dynamic NCPA)")
    parser.add_argument("--checkpoint", choices=("latest", "best"), default="latest")
    parser.add_argument("--run", type=Path, default=None, help="evaluate this existing run instead of training")
    parser.add_argument("--curves", type=Path, default=None, metavar="PNG",
                        help="only draw the validation curves of the runs given as arguments into PNG")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of the train config (with --curves: run dirs)")
    args = parser.parse_args(argv)
    if args.curves is not None:
        try:
            print(plot_curves([Path(r) for r in args.overrides], args.curves))
        except (ConfigError, OSError) as exc:
            print(f"po4ncpa: error: {exc}", file=sys.stderr)
            return 2
        return 0
    try:
        if args.run is None:
            from ..commands import train

            minutes = args.minutes if args.minutes is not None else (30.0 if args.episodes is None else None)
            budget = [f"train.max_minutes={'null' if minutes is None else minutes}"]
            if args.episodes is not None:
                budget.append(f"train.episodes={args.episodes}")
            cfg = compose("train", list(args.overrides) + budget)
            if args.episodes is None and not any(o.startswith("train.episodes=") for o in args.overrides):
                cfg.train.episodes = 10 ** 9  # the wall time is the budget
            stamp = datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
            default_dir = Path("outputs/bench-learning") / f"{cfg.coronagraph.type}_{cfg.ncpa.mode}" / stamp
            cfg.train.run_dir = str(args.out if args.out is not None else default_dir)
            run_dir = train.run(cfg)
        else:
            run_dir = args.run
        result = evaluate_run(run_dir, args.eval_episodes, args.eval_seed, args.checkpoint, steps=args.eval_steps)
    except (ConfigError, UserError) as exc:
        print(f"po4ncpa: error: {exc}", file=sys.stderr)
        return 2
    write_json_atomic(Path(run_dir) / "bench_learning.json", result)
    print(format_table(result), flush=True)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
