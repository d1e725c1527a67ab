"""``make bench``: simulation speed and memory of the torch and HCIPy engines (issues 2 and 5).

Prints, in one run, at ``telescope.pupil_pixels`` = 128 (default):

1. Environment frames per second for SVC and VVC, static and dynamic NCPA: HCIPy through
   ``NcpaEnv`` (one wavefront at a time; every episode's reset, i.e. its new screen, included;
   also its steps per second without resets, issue 2 item 7), and torch through ``NcpaVectorEnv``
   with ``--batch`` sub-environments (default 64). The ratio torch / HCIPy, and each run's peak
   memory: resident set size of its own process (``resource.getrusage``) and, on a GPU,
   ``torch.cuda.max_memory_allocated``. Each figure is measured in a fresh subprocess.
2. Wall time of the paper's static evaluation protocol (500 episodes x 20 steps, the PO4NCPA agent
   and the three baselines on the same screens, ``po4ncpa_cli.evaluation.simulate`` with the torch
   engine) and of one dynamic episode of 5000 steps for the four controllers. The agent is the
   real ``Po4ncpaAgent`` (its configured networks, untrained weights: the cost of a forward
   pass does not depend on the weights).

3. (``--methods``) the engine's three methods and HCIPy, engine only.
4. The phase-diversity controller (:mod:`po4ncpa_cli.agents.phase_diversity`, its configured
   defaults): milliseconds per frame per episode in its ``act``, next to the engine's (the
   simulator's) on the same frames, for SVC and VVC static episodes; with ``--estimator <file>``
   also with that learned estimator (:mod:`po4ncpa_cli.estimation.learned`) in each of its uses
   (lead, start, alone), on the estimator's coronagraph, and the network's forward pass alone.

Threads: both engines get ``--threads`` threads (torch's and the BLAS / OpenMP / numexpr pools of
NumPy, SciPy and HCIPy). The default is 1: on this shared 2-core machine two threads per process
make both engines slower (measured: HCIPy's VVC 4 frames/s with two threads against 19 with
one, torch's 132 against 153, under a load average of ~7), and one thread gives the fairer,
more repeatable ratio. ``--threads 2`` measures the other case.

``--quick`` runs shorter versions (fewer frames; the protocol on 1/10 of its episodes and
a 1000-step dynamic episode, extrapolated and labelled so). The machine's load average is printed: other processes on
a shared machine slow both engines, so compare figures of one run only.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import OmegaConf

BASE = ("seed=0",)
# The bench's subprocesses share the torch operators through a temporary disk cache (one build
# per optical system instead of one per subprocess); set in main().
_CACHE_DIR = ""


def _peak_memory() -> dict[str, float]:
    out = {"rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}
    try:
        import torch

        if torch.cuda.is_available() and torch.cuda.is_initialized():
            out["cuda_mb"] = torch.cuda.max_memory_allocated() / 2 ** 20
    except Exception:  # pragma: no cover - torch always importable here
        pass
    return out


def _setup(job: dict[str, Any]) -> None:
    import torch

    torch.set_num_threads(int(job["threads"]))


# ---------------------------------------------------------------------------------------------
# Workers (run in a subprocess each; print one JSON line)
# ---------------------------------------------------------------------------------------------
def worker_env(job: dict[str, Any]) -> dict[str, Any]:
    """Frames per second of one engine through the Gymnasium API."""
    _setup(job)
    from ..sim.env import make_env

    over = list(BASE) + [f"coronagraph={job['coronagraph']}", f"ncpa={job['ncpa']}", f"sim.engine={job['engine']}",
                         f"telescope.pupil_pixels={job['pixels']}", f"device={job['device']}"]
    episodes, steps = int(job["episodes"]), 20
    over.append(f"sim.episode_steps={steps}")
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    if job["engine"] == "hcipy":
        env = make_env(*over)
        env.reset(seed=0)
        build_s = time.perf_counter() - t0
        n_modes = env.action_space.shape[0]
        frames, step_s, t_start = 0, 0.0, time.perf_counter()
        for _ in range(episodes):
            env.reset()
            frames += 1
            for _ in range(steps):
                a = rng.standard_normal(n_modes) * 20e-9
                t = time.perf_counter()
                env.step(a)
                step_s += time.perf_counter() - t
                frames += 1
        wall = time.perf_counter() - t_start
        return {"fps": frames / wall, "steps_per_s": episodes * steps / step_s, "frames": frames, "wall_s": wall,
                "build_s": build_s, **_peak_memory()}
    B = int(job["batch"])
    env = make_env(*over, num_envs=B)
    env.reset(seed=0)
    n_modes = env.single_action_space.shape[0]
    for _ in range(steps + 1):  # one warm-up episode (first use of every kernel)
        env.step(rng.standard_normal((B, n_modes)) * 20e-9)
    build_s = time.perf_counter() - t0
    if env.sim.engine.device.type == "cuda":
        import torch

        torch.cuda.synchronize()
    t_start = time.perf_counter()
    n = episodes * (steps + 1)  # NEXT_STEP autoreset: the step after a truncation is the reset frame
    for _ in range(n):
        env.step(rng.standard_normal((B, n_modes)) * 20e-9)
    wall = time.perf_counter() - t_start
    return {"fps": n * B / wall, "frames": n * B, "wall_s": wall, "build_s": build_s,
            "rank": env.sim.engine.rank, "device": str(env.sim.engine.device), **_peak_memory()}


def worker_protocol(job: dict[str, Any]) -> dict[str, Any]:
    """Wall time of the evaluation protocol (``po4ncpa_cli.evaluation.simulate``), torch engine."""
    _setup(job)
    from ..agents import AgentSpec, make_agent, make_baseline
    from ..config import compose
    from ..devices import resolve_device
    from ..evaluation import Protocol, controller_labels, simulate
    from ..sim.simulator import Simulator

    mode, episodes, steps, nb = job["ncpa"], int(job["episodes"]), int(job["steps"]), int(job["batch_episodes"])
    over = list(BASE) + ["run=bench", "eval=paper", f"ncpa={mode}", f"coronagraph={job['coronagraph']}",
                         "sim.engine=torch", f"device={job['device']}", f"telescope.pupil_pixels={job['pixels']}",
                         f"eval.{mode}.episodes={episodes}", f"eval.{mode}.steps={steps}",
                         f"eval.{mode}.discard={min(int(job['discard']), steps - 1)}",
                         f"evaluate.batch_episodes={nb}", "evaluate.progress_every_s=0",
                         # the paper's four controllers (phase diversity has its own section, 4.)
                         "evaluate.controllers=[agent,open_loop,fitting,fitting_delay]"]
    cfg = compose("evaluate", over)
    t0 = time.perf_counter()
    protocol = Protocol.from_config(cfg)
    labels = controller_labels(cfg)
    sim = Simulator(cfg, num_envs=len(labels) * min(nb, protocol.episodes))
    spec = AgentSpec.from_simulator(sim)
    device = resolve_device(str(cfg.device))
    # The run's agent untrained (acting costs the same) and the baselines, as po4ncpa evaluate builds them.
    controllers = {label: make_agent(cfg.agent, spec, device=device, seed=0) if label == str(cfg.agent.name)
                   else make_baseline(label, spec, device=device) for label in labels}
    build_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    simulate(cfg, controllers, protocol, sim, log=lambda *a, **k: None)
    wall = time.perf_counter() - t1
    agent = type(controllers[labels[0]]).__module__ + "." + type(controllers[labels[0]]).__name__
    return {"wall_s": wall, "build_s": build_s, "controllers": labels, "agent": agent,
            "sub_envs": sim.num_envs, **_peak_memory()}


def worker_method(job: dict[str, Any]) -> dict[str, Any]:
    """Engine only: ms per frame of ``science_images`` for one method on a batch of screens."""
    _setup(job)
    import torch

    from ..config import compose
    from ..config.sections import section
    from ..ncpa.screens import STREAM_NCPA, episode_seed
    from ..optics.system import OpticalSystem
    from ..ncpa.torch_screens import TorchNcpa
    from ..optics.torch_engine import TorchEngine

    cfg = compose("system", list(BASE) + [f"coronagraph={job['coronagraph']}", f"telescope.pupil_pixels={job['pixels']}"])
    optics = OpticalSystem.from_config(cfg)
    B = int(job["batch"])
    t0 = time.perf_counter()
    if job["method"] == "hcipy":
        eng = TorchEngine(optics, method="transforms")
    else:
        eng = TorchEngine(optics, device=job["device"], method=job["method"])
    build_s = time.perf_counter() - t0
    ncpa = TorchNcpa(eng, section(cfg, "ncpa"), 0.1, B, 2)
    for b in range(B):
        ncpa.reset(b, episode_seed(0, b, STREAM_NCPA))
    opd = ncpa.opd
    if job["method"] == "hcipy":
        full = eng.full_opd(opd).double().numpy()[:8]
        optics.engine.science_images(full[:1])
        t = time.perf_counter()
        optics.engine.science_images(full)
        return {"ms_per_frame": (time.perf_counter() - t) / len(full) * 1e3, "build_s": 0.0, **_peak_memory()}
    with torch.no_grad():
        eng.science_images(opd)
        n = 5
        t = time.perf_counter()
        for _ in range(n):
            eng._last_phasor = None
            eng.science_images(opd)
        dt = (time.perf_counter() - t) / n
    return {"ms_per_frame": dt / B * 1e3, "build_s": build_s, "rank": eng.rank, **_peak_memory()}


def worker_phase_diversity(job: dict[str, Any]) -> dict[str, Any]:
    """The phase-diversity controller (its configured defaults) on ``batch`` static episodes of 20
    frames, torch engine: ms per frame per episode in its ``act`` and in the simulator."""
    _setup(job)
    from ..agents import AgentSpec, make_baseline
    from ..config import compose
    from ..devices import resolve_device
    from ..runner import run_controllers
    from ..sim.simulator import Simulator

    cfg = compose("train", list(BASE) + [f"coronagraph={job['coronagraph']}", "sim.engine=torch", f"device={job['device']}",
                                         f"telescope.pupil_pixels={job['pixels']}"])
    B, steps = int(job["batch"]), 20
    t0 = time.perf_counter()
    sim = Simulator(cfg, num_envs=B)
    spec, device = AgentSpec.from_simulator(sim), resolve_device(job["device"])
    if job.get("agent"):  # the controller with these agent.* settings (the learned estimator's)
        from ..agents import make_agent
        from ..config.compose import agent_config

        controller = make_agent(OmegaConf.merge(agent_config("phase_diversity"), job["agent"]), spec, device=device)
    else:
        controller = make_baseline("phase_diversity", spec, device=device)
    build_s = time.perf_counter() - t0
    res = run_controllers(sim, {"pd": controller}, 1000, list(range(B)), steps, keep_images=False)["pd"]
    frames = B * steps
    out = {"agent_ms": 1e3 * res["timing"]["agent_s"] / frames, "sim_ms": 1e3 * res["timing"]["simulation_s"] / frames,
           "build_s": build_s, "strehl": float(np.mean(res["strehl"][:, 3:])), **_peak_memory()}
    if controller.estimator.learned is not None:  # the network's forward pass alone, the same batch, 50 times
        import torch

        net, n_det = controller.estimator.learned, controller.model.n_det
        y, shape = torch.zeros((B, n_det)), torch.zeros((B, controller.model.n_total), dtype=torch.float64)
        net.reset()
        net.update(y, shape)
        t = time.perf_counter()
        for _ in range(50):
            net.update(y, shape)
        out["network_ms"] = 1e3 * (time.perf_counter() - t) / (50 * B)
    return out


WORKERS = {"env": worker_env, "protocol": worker_protocol, "method": worker_method,
           "phase_diversity": worker_phase_diversity}


def _run(job: dict[str, Any], timeout_s: float) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "po4ncpa_cli.tools.bench", "--worker", json.dumps(job)]
    # Both engines get the same number of threads: torch's, and the BLAS / OpenMP / numexpr pools
    # that NumPy, SciPy and HCIPy use.
    n = str(job["threads"])
    env = dict(os.environ, OMP_NUM_THREADS=n, OPENBLAS_NUM_THREADS=n, MKL_NUM_THREADS=n, NUMEXPR_NUM_THREADS=n,
               PO4NCPA_OPERATOR_CACHE=_CACHE_DIR)
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout_s:.0f} s"}
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        return {"error": tail[0]}
    return json.loads(lines[-1])


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------
def _mem(r: dict[str, Any]) -> str:
    s = f"{r['rss_mb']:.0f} MB RSS"
    if "cuda_mb" in r:
        s += f", {r['cuda_mb']:.0f} MB CUDA"
    return s


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m po4ncpa_cli.tools.bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="short version (fewer frames, protocol extrapolated)")
    p.add_argument("--batch", type=int, default=64, help="torch sub-environments (default 64)")
    p.add_argument("--pixels", type=int, default=128, help="telescope.pupil_pixels (default 128)")
    p.add_argument("--device", default="cpu", help="torch device: cpu | cuda | auto (default cpu)")
    p.add_argument("--threads", type=int, default=1,
                   help="CPU threads of torch and of NumPy/SciPy/HCIPy's BLAS in every measurement (default 1)")
    p.add_argument("--no-env", action="store_true", help="skip the environment frames-per-second figures (1.)")
    p.add_argument("--no-protocol", action="store_true", help="skip the evaluation-protocol timings")
    p.add_argument("--no-phase-diversity", action="store_true", help="skip the phase-diversity controller's timings")
    p.add_argument("--methods", action="store_true",
                   help="also time the torch engine's three methods (lowrank, dense, transforms) and HCIPy, engine only")
    p.add_argument("--estimator", default=None,
                   help="also time the phase-diversity controller with this learned estimator file (4.): as its "
                        "fit's start, and alone (python -m po4ncpa_cli.tools.train_estimator)")
    p.add_argument("--json", default=None, help="also write all figures to this JSON file")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    return p


def _bench_env(args, common: dict[str, Any], results: dict[str, Any]) -> None:
    """1. Environment frames per second, HCIPy and torch (``results['env']``)."""
    print("\n1. Environment frames per second (HCIPy: NcpaEnv, one wavefront at a time, resets included;"
          f" torch: NcpaVectorEnv, {args.batch} sub-environments)")
    print(f"  {'coronagraph':<11} {'NCPA':<8} {'HCIPy fps':>10} {'HCIPy steps/s':>14} {'torch fps':>10} {'ratio':>7}"
          f"   peak memory (HCIPy | torch)")
    ep_h, ep_t = (1, 1) if args.quick else (2, 2)
    results["env"] = []
    for cor in ("svc", "vvc"):
        for mode in ("static", "dynamic"):
            h = _run({"kind": "env", "engine": "hcipy", "coronagraph": cor, "ncpa": mode, "episodes": ep_h, **common}, 1800)
            t = _run({"kind": "env", "engine": "torch", "coronagraph": cor, "ncpa": mode, "episodes": ep_t,
                      "batch": args.batch, **common}, 1800)
            row = {"coronagraph": cor, "ncpa": mode, "hcipy": h, "torch": t}
            results["env"].append(row)
            if "error" in h or "error" in t:
                print(f"  {cor:<11} {mode:<8} failed: {h.get('error') or t.get('error')}")
                continue
            row["ratio"] = t["fps"] / h["fps"]
            print(f"  {cor:<11} {mode:<8} {h['fps']:10.1f} {h['steps_per_s']:14.1f} {t['fps']:10.0f} {row['ratio']:7.1f}"
                  f"   {_mem(h)} | {_mem(t)}", flush=True)
    ranks = sorted({r["torch"].get("rank") for r in results["env"] if "rank" in r["torch"]})
    print(f"  (torch: low-rank operator, rank {', '.join(map(str, ranks))} per charge; frames over "
          f"{ep_t} x 21 steps of {args.batch} sub-environments after a warm-up episode. HCIPy: {ep_h} x 21 frames.)")
    print("  Bar (issue 5): ratio >= 10 for SVC and VVC at batch 64.")


def _bench_protocol(args, common: dict[str, Any], results: dict[str, Any]) -> None:
    """2. Wall time of the evaluation protocol, torch engine (``results['protocol']``)."""
    scale = 10 if args.quick else 1
    eps = 500 // scale
    nb = 16  # 4 controllers x 16 episodes = 64 sub-environments
    dyn_steps = 1000 if args.quick else 5000
    print(f"\n2. Evaluation protocol, torch engine (po4ncpa_cli.evaluation.simulate; 4 controllers x {nb} episodes"
          f" = {4 * nb} sub-environments per batch)")
    results["protocol"] = {}
    for cor in ("svc", "vvc"):
        r = _run({"kind": "protocol", "coronagraph": cor, "ncpa": "static", "episodes": eps, "steps": 20,
                  "discard": 3, "batch_episodes": nb, **common}, 3600)
        results["protocol"][f"static_{cor}"] = r
        if "error" in r:
            print(f"  static {cor}: failed: {r['error']}")
            continue
        extra = f" (measured on {eps} episodes, x{scale} extrapolated)" if scale > 1 else ""
        print(f"  static, {cor.upper()}: 500 episodes x 20 steps, controllers {', '.join(r['controllers'])}: "
              f"{r['wall_s'] * scale:.0f} s{extra}; set-up {r['build_s']:.0f} s; {_mem(r)}", flush=True)
    r = _run({"kind": "protocol", "coronagraph": "svc", "ncpa": "dynamic", "episodes": 1, "steps": dyn_steps,
              "discard": 500, "batch_episodes": 1, **common}, 3600)
    results["protocol"]["dynamic_svc"] = r
    if "error" in r:
        print(f"  dynamic: failed: {r['error']}")
    else:
        f = 5000 / dyn_steps
        extra = f" (measured on {dyn_steps} steps, x{f:.0f} extrapolated)" if f > 1 else ""
        print(f"  dynamic, SVC: one episode of 5000 steps for the 4 controllers at once: {r['wall_s'] * f:.0f} s{extra};"
              f" set-up {r['build_s']:.0f} s; {_mem(r)}")
        results["protocol"]["agent"] = r.get("agent")
    print(f"  Agent: {results['protocol'].get('agent', 'po4ncpa_cli.agents.po4ncpa.Po4ncpaAgent')} (real networks,"
          f" untrained weights). Bar (issue 5): static protocol < 300 s on this CPU.")


def _bench_methods(args, common: dict[str, Any], results: dict[str, Any]) -> None:
    """3. The torch engine's methods and HCIPy, engine only (``results['methods']``)."""
    print(f"\n3. Engine only (science_images), ms per frame, batch {args.batch} (HCIPy: one at a time)")
    results["methods"] = {}
    for cor in ("svc", "vvc"):
        cells = []
        for method in ("hcipy", "transforms", "dense", "lowrank"):
            r = _run({"kind": "method", "coronagraph": cor, "method": method, "batch": args.batch, **common}, 1800)
            results["methods"][f"{cor}_{method}"] = r
            cells.append(f"{method} " + (f"{r['ms_per_frame']:.3f} (build {r['build_s']:.0f} s, {_mem(r)})"
                                         if "error" not in r else f"failed: {r['error']}"))
        print(f"  {cor.upper()}: " + "; ".join(cells), flush=True)


def _bench_phase_diversity(args, common: dict[str, Any], results: dict[str, Any]) -> None:
    """4. The phase-diversity controller's time per frame (``results['phase_diversity']``)."""
    nb = 4 if args.quick else 16
    print(f"\n4. Phase-diversity controller (conf/agent/phase_diversity.yaml), {nb} static episodes x 20 frames at "
          "once: ms per frame per episode")
    results["phase_diversity"] = {}
    rows = [(cor, cor.upper(), {}) for cor in ("svc", "vvc")]
    if args.estimator:  # on the estimator's own coronagraph
        from ..estimation.learned import LearnedEstimator

        cor = LearnedEstimator.load(args.estimator).meta["system"]["coronagraph"]["type"]
        rows += [(cor, f"{cor.upper()} + estimator ({use})", {"estimator": str(Path(args.estimator).resolve()),
                                                               "estimator_use": use})
                 for use in ("lead", "start", "alone")]
    for cor, label, agent in rows:
        r = _run({"kind": "phase_diversity", "coronagraph": cor, "batch": nb, "agent": agent, **common}, 3600)
        results["phase_diversity"][label] = r
        if "error" in r:
            print(f"  {label}: failed: {r['error']}")
            continue
        print(f"  {label}: controller {r['agent_ms']:.1f} ms, engine (simulation) {r['sim_ms']:.2f} ms, ratio "
              f"{r['agent_ms'] / r['sim_ms']:.0f}; mean Strehl of frames 3-19 {100 * r['strehl']:.2f} %; set-up "
              f"{r['build_s']:.0f} s; {_mem(r)}"
              + (f"; the network alone {r['network_ms']:.2f} ms" if "network_ms" in r else ""), flush=True)
    print("  Goal (issue 21): controller <= 10 ms per frame per episode on one core.")


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.worker:
        job = json.loads(args.worker)
        print(json.dumps(WORKERS[job.pop("kind")](job)), flush=True)
        return 0

    import hcipy
    import torch

    import tempfile

    global _CACHE_DIR
    cache = tempfile.TemporaryDirectory(prefix="po4ncpa-bench-")
    _CACHE_DIR = cache.name
    t_bench = time.perf_counter()
    common = {"pixels": args.pixels, "device": args.device, "threads": args.threads}
    print(f"po4ncpa bench: N = {args.pixels} pupil pixels, torch batch {args.batch}, device {args.device}, "
          f"torch threads {args.threads}, {os.cpu_count()} CPU cores ({platform.processor() or platform.machine()}), "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"  torch {torch.__version__}, hcipy {hcipy.__version__}, numpy {np.__version__}; "
          f"{'quick' if args.quick else 'full'} run")
    results: dict[str, Any] = {"settings": vars(args) | {"load_average_start": os.getloadavg()[0]}}

    if not args.no_env:
        _bench_env(args, common, results)
    if not args.no_protocol:
        _bench_protocol(args, common, results)
    if args.methods:
        _bench_methods(args, common, results)
    if not args.no_phase_diversity:
        _bench_phase_diversity(args, common, results)
    print(f"\nbench finished in {time.perf_counter() - t_bench:.0f} s; load average now {os.getloadavg()[0]:.1f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2, default=str)
    cache.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
