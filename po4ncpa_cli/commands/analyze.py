"""``po4ncpa analyze run=<eval dir | train run>``: what the trained policy does.

From the evaluation's episode files: the closed-loop rejection of every controller (dynamic
evaluations) and the mean command per mode; by simulating the run's agent (and fitting + delay,
the integrator it is compared with) on single-mode steps: gain, sign and settling per mode.
Writes ``analysis.md``, ``analysis.json`` and the figures into the eval directory, then
rewrites its ``report.md`` with the short table. Computations: :mod:`po4ncpa_cli.analysis`.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from .. import analysis as an
from ..agents import AgentSpec, make_baseline
from ..config import recorded_config, validate
from ..config.budget import check_memory
from ..config.sections import section
from ..devices import resolve_device
from ..errors import ConfigError, UserError, exit_on_error
from ..evaluation import load_run_config, load_trained_agent
from ..io.checkpoint import SYSTEM_SECTIONS
from ..io.resume import evaluation_target
from ..report.figures import controller_order
from ..report.markdown import is_eval_dir, latest_eval_dir, load_summary, train_run_of, write_analysis, write_report
from ..sim.simulator import Simulator

#: Controllers whose step response is measured: the run's agent and the integrator beside it.
STEP_CONTROLLERS = ("fitting_delay",)


def analyze(target: Path, nperseg: int = 128, log=print) -> list[Path]:
    """``po4ncpa analyze`` from Python: the paths of ``analysis.md`` and the rewritten ``report.md``."""
    target = Path(target)
    if not target.is_dir():
        raise UserError(f"run={target}: no such directory")
    eval_dir = target if is_eval_dir(target) else latest_eval_dir(target)
    if eval_dir is None:
        raise UserError(f"run={target}: neither an evaluation (summary.json) nor an evaluated train run")
    summary = load_summary(eval_dir)
    try:  # the config inside a received summary is data like any recorded config, checked before use
        cfg = recorded_config(summary["config"])
        validate(cfg)
        for name in (*SYSTEM_SECTIONS, "sim"):
            section(cfg, name)
    except ConfigError as exc:
        raise UserError(f"{eval_dir / 'summary.json'}: its recorded config is not valid ({exc})") from None
    names = controller_order(summary)
    agent_name = summary["agent"]
    discard = int(summary["protocol"]["discard"])
    noll = summary["noll_indices"]
    check_memory(cfg, 2 * len(noll), "dm.n_modes (two step-response episodes a mode)", held=False)
    curves = None
    present = [n for n in names if n != "open_loop"]
    if summary["ncpa_mode"] == "dynamic" and present:
        files = {name: Path(eval_dir) / summary["files"][name] for name in present}
        curves = an.rejection_curves(files, discard, float(cfg.camera.frame_rate_hz), noll, nperseg)
    if summary.get("run") is None:  # its files read and checked; nothing simulated or written (report.md included)
        raise UserError(f"{eval_dir}: an evaluation without a trained run (run=none); po4ncpa analyze reads a "
                        "trained policy's evaluation (run=<train run> or its eval directory)")
    n = len(noll)
    sim = Simulator(cfg, num_envs=2 * n)
    spec = AgentSpec.from_simulator(sim)
    responses = {}
    for name in [agent_name, *STEP_CONTROLLERS]:
        if name not in names or name in responses:
            continue
        if name == agent_name:
            run_dir = train_run_of(eval_dir, summary, follow_record=True)
            if run_dir is None:
                raise UserError(f"{eval_dir}: the train run it evaluated ({summary['run']}) is not there any more")
            agent, _ = load_trained_agent(run_dir, cfg, spec, resolve_device(str(cfg.device)),
                                          str(cfg.evaluate.checkpoint), load_run_config(run_dir))
        else:
            agent = make_baseline(name, spec)
        log(f"po4ncpa analyze: step response of {name} ({2 * n} episodes of {cfg.sim.episode_steps} frames)")
        responses[name] = an.step_response(sim, agent, seed=int(cfg.seed))
    mean = an.mean_commands(Path(eval_dir) / summary["files"][agent_name], discard) if agent_name in names else None
    result = an.summarize(curves, responses, mean, agent_name, noll, int(cfg.sim.episode_steps), nperseg)
    return [write_analysis(eval_dir, result, curves, responses, mean, summary), write_report(eval_dir)]


@exit_on_error
def run(cfg: DictConfig) -> list[Path]:
    """Entry point of ``po4ncpa analyze``: user mistakes exit 2 with one line."""
    target = evaluation_target(cfg, "an eval directory or an evaluated train run, "
                                    "e.g. po4ncpa analyze run=outputs/train/svc_dynamic/<time>")
    paths = analyze(target, int(cfg.analyze.nperseg))
    for p in paths:
        print(f"po4ncpa analyze: {p}")
    return paths
