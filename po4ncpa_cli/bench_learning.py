"""``make bench-learning``: train PO4NCPA for a wall-time budget, then compare it with the baselines.

    python -m po4ncpa_cli.bench_learning [--minutes 30] [--eval-episodes 40] [overrides ...]
    python -m po4ncpa_cli.bench_learning --run <run dir> [--eval-episodes 40]   # evaluate only

Training is ``po4ncpa train`` (:func:`po4ncpa_cli.train.run`) with ``train.max_minutes`` set,
into ``outputs/bench-learning/<coronagraph>_<ncpa>/<time>/``. Evaluation runs the trained policy
(the latest checkpoint: the final policy, without exploration) and the three baselines on the
same ``--eval-episodes`` screens of seed ``--eval-seed`` (independent of the training screens)
with the same photon-noise seeds, and prints, over frames 4..T of every episode (the paper drops
the first three steps), the mean residual RMS (nm) and mean Strehl of each controller, and the
ratio po4ncpa / open loop. The table is also written to ``bench_learning.json`` in the run.
"""

from __future__ import annotations

import argparse
import sys
import time
from datetime import datetime
from pathlib import Path
from typing import Optional, Sequence

from omegaconf import OmegaConf

from .agents import AgentSpec, make_agent
from .agents.rollout import run_episodes, summarize
from .checkpoint import BEST, LATEST, checkpoint_dir, load_agent, load_checkpoint
from .config import ConfigError, compose
from .sim import Simulator
from .storage import write_json_atomic

BASELINES = ("open_loop", "fitting", "fitting_delay")


def evaluate_run(run_dir: Path, episodes: int, seed: int, checkpoint: str = LATEST, num_envs: Optional[int] = None,
                 engine: Optional[str] = None) -> dict:
    """Residual RMS and Strehl of the run's agent and of the baselines on the same seeded episodes."""
    payload = load_checkpoint(checkpoint_dir(run_dir) / checkpoint)
    cfg = OmegaConf.create(payload["config_yaml"])
    if engine is not None:
        cfg.sim.engine = engine
    sim = Simulator(cfg, num_envs=int(num_envs or cfg.train.get("num_envs", 1)))
    spec = AgentSpec.from_simulator(sim)
    controllers = {"po4ncpa": load_agent(checkpoint_dir(run_dir) / checkpoint, spec)}
    for name in BASELINES:
        controllers[name] = make_agent(OmegaConf.create({"name": name, "gain": 1.0}), spec)
    table = {}
    for name, agent in controllers.items():
        t0 = time.perf_counter()
        res = run_episodes(sim, agent, seed, range(episodes), keep_images=False)
        table[name] = {**summarize(res, skip=3), "wall_s": time.perf_counter() - t0}
    trainer = payload["trainer"]
    return {"run": str(run_dir), "checkpoint": checkpoint, "eval_seed": seed, "eval_episodes": episodes,
            "train_episodes": int(trainer.get("episode", 0)), "train_frames": int(trainer.get("frames", 0)),
            "train_wall_s": float(trainer.get("elapsed_s", 0.0)), "coronagraph": str(cfg.coronagraph.type),
            "ncpa": str(cfg.ncpa.mode), "n_modes": int(cfg.dm.n_modes), "pupil_pixels": int(cfg.telescope.pupil_pixels),
            "noise": bool(cfg.camera.noise), "controllers": table,
            "po4ncpa_over_open_loop_rms": table["po4ncpa"]["residual_rms_nm"] / table["open_loop"]["residual_rms_nm"]}


def format_table(result: dict) -> str:
    lines = [f"bench-learning: {result['coronagraph']} {result['ncpa']}, {result['n_modes']} modes, "
             f"N={result['pupil_pixels']}, noise={'on' if result['noise'] else 'off'}; trained "
             f"{result['train_episodes']} episodes ({result['train_frames']} frames) in {result['train_wall_s'] / 60:.1f} min; "
             f"evaluated on {result['eval_episodes']} episodes of seed {result['eval_seed']} (frames 4..T)",
             f"{'controller':<14} {'residual RMS (nm)':>18} {'median (nm)':>12} {'Strehl':>8}"]
    for name, row in result["controllers"].items():
        lines.append(f"{name:<14} {row['residual_rms_nm']:>18.1f} {row['residual_rms_nm_median']:>12.1f} {row['strehl']:>8.4f}")
    ratio = result["po4ncpa_over_open_loop_rms"]
    lines.append(f"po4ncpa / open loop residual RMS = {ratio:.3f} (bar: <= 0.5: {'PASS' if ratio <= 0.5 else 'FAIL'})")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m po4ncpa_cli.bench_learning", description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=30.0, help="training wall-time budget (default 30)")
    parser.add_argument("--eval-episodes", type=int, default=40, help="evaluation episodes (default 40)")
    parser.add_argument("--eval-seed", type=int, default=1000, help="seed of the evaluation screens (default 1000)")
    parser.add_argument("--checkpoint", choices=("latest", "best"), default="latest")
    parser.add_argument("--run", type=Path, default=None, help="evaluate this existing run instead of training")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of the train config")
    args = parser.parse_args(argv)
    ckpt = LATEST if args.checkpoint == "latest" else BEST
    try:
        if args.run is None:
            from . import train

            cfg = compose("train", list(args.overrides) + [f"train.max_minutes={args.minutes}"])
            if not any(o.startswith("train.episodes=") for o in args.overrides):
                cfg.train.episodes = 10 ** 9  # the wall time is the budget
            stamp = datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
            cfg.train.run_dir = str(Path("outputs/bench-learning") / f"{cfg.coronagraph.type}_{cfg.ncpa.mode}" / stamp)
            run_dir = train.run(cfg)
        else:
            run_dir = args.run
        result = evaluate_run(run_dir, args.eval_episodes, args.eval_seed, ckpt)
    except ConfigError as exc:
        print(f"po4ncpa: error: {exc}", file=sys.stderr)
        return 2
    write_json_atomic(Path(run_dir) / "bench_learning.json", result)
    print(format_table(result), flush=True)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
