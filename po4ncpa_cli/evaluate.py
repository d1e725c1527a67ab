"""``po4ncpa evaluate run=<train run directory>``: the paper's evaluation protocol (Sec. 3).

Rebuilds the system from ``<run>/.hydra/config.yaml`` (overrides replace its values key by key),
loads the trained agent from the run's checkpoint, and runs it with the three baselines (open
loop, fitting, fitting + delay) on the same NCPA screens and photon-noise seeds: episode ``k`` of
every controller is episode ``eval.first_episode + k`` of seed ``eval.seed`` (the run's seed by
default), see :func:`po4ncpa_cli.ncpa.episode_seed`.

Protocol (``eval=quick`` default, ``eval=paper``): ``eval.<mode>.episodes`` episodes of
``eval.<mode>.steps`` frames for ``ncpa.mode`` = static or dynamic. Frame 0 of an episode is
taken with a flat DM; the command computed from frame ``t`` acts on frame ``t + 1``; frames
``t < eval.<mode>.discard`` are left out of every metric. All controllers and several episodes
run at once in one batched :class:`~po4ncpa_cli.sim.Simulator` (``evaluate.batch_episodes``).

Writes into ``<run>/eval/<time>/``:

* ``episodes_<controller>.h5``: the episodes (layout of :mod:`po4ncpa_cli.storage`, documented
  in the README), with per-episode noise-free mean images over the retained frames;
* ``summary.json``: the metrics of :mod:`po4ncpa_cli.metrics` per controller and the run's
  metadata (keys documented in the README);
* ``report.md`` and figures (:mod:`po4ncpa_cli.report`) unless ``evaluate.report=false``.

Everything is simulated first and written at the end, each file atomically, so an interrupted
evaluation (Ctrl-C, SIGTERM) leaves no partial file and no summary.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator, Optional, Sequence

import numpy as np
from omegaconf import DictConfig, OmegaConf

from .cli import UserError
from .config import ConfigError, to_yaml, validate
from .metrics import radial_orders, raw_contrast, summarize_controller

SUMMARY_SCHEMA = "po4ncpa-eval-summary"
SUMMARY_SCHEMA_VERSION = 1
BASELINE_NAMES = ("open_loop", "fitting", "fitting_delay")
#: Top-level keys of the evaluate config that are the evaluation's own, never the run's.
EVAL_KEYS = ("run", "eval", "evaluate")


def new_eval_dir(run_dir: Path) -> Path:
    """A fresh ``<run>/eval/<time>`` (``_1``, ``_2``, ... appended if that second is taken)."""
    base = Path(run_dir) / "eval" / datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    path, k = base, 0
    while True:
        try:
            path.mkdir(parents=True)
            return path
        except FileExistsError:
            k += 1
            path = base.with_name(f"{base.name}_{k}")


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------
EXTRA_CHECKS = [
    ("eval.static.episodes", lambda v, c: isinstance(v, int) and v >= 1, "an integer >= 1"),
    ("eval.dynamic.episodes", lambda v, c: isinstance(v, int) and v >= 1, "an integer >= 1"),
    ("eval.static.steps", lambda v, c: isinstance(v, int) and v >= 2, "an integer >= 2"),
    ("eval.dynamic.steps", lambda v, c: isinstance(v, int) and v >= 2, "an integer >= 2"),
    ("eval.static.discard", lambda v, c: isinstance(v, int) and 0 <= v < c.eval.static.steps,
     "an integer in [0, eval.static.steps)"),
    ("eval.dynamic.discard", lambda v, c: isinstance(v, int) and 0 <= v < c.eval.dynamic.steps,
     "an integer in [0, eval.dynamic.steps)"),
    ("eval.seed", lambda v, c: v is None or (isinstance(v, int) and v >= 0), "null or a non-negative integer"),
    ("eval.first_episode", lambda v, c: isinstance(v, int) and v >= 0, "a non-negative integer"),
    ("evaluate.batch_episodes", lambda v, c: isinstance(v, int) and v >= 1, "an integer >= 1"),
    ("evaluate.engine", lambda v, c: v in (None, "hcipy", "torch"), "null, hcipy or torch"),
    ("evaluate.controllers", lambda v, c: len(v) >= 1 and len(set(v)) == len(v)
     and all(x in ("agent",) + BASELINE_NAMES for x in v),
     f"a non-empty list of distinct names from: agent, {', '.join(BASELINE_NAMES)}"),
]


def load_run_config(run_dir) -> DictConfig:
    """The resolved config a train run saved; one-line :class:`UserError` otherwise.

    ``<run>/.hydra/config.yaml`` (Hydra's record of the job), or, for a run written elsewhere
    (``train.run_dir``), the config recorded in its checkpoint (``best.pt``, else ``latest.pt``).
    """
    if run_dir is None or str(run_dir) in ("", "???", "None"):
        raise UserError("run= is required: the train run directory to evaluate, "
                        "e.g. po4ncpa evaluate run=outputs/train/svc_static/<time>")
    path = Path(str(run_dir))
    if not path.is_dir():
        raise UserError(f"run={run_dir}: no such directory")
    cfg_path = path / ".hydra" / "config.yaml"
    if cfg_path.is_file():
        try:
            cfg = OmegaConf.load(cfg_path)
        except Exception as exc:  # YAML errors come in several types
            raise UserError(f"{cfg_path}: unreadable config ({str(exc).splitlines()[0]})") from None
    else:
        found = [path / "checkpoints" / name for name in ("best.pt", "latest.pt") if (path / "checkpoints" / name).is_file()]
        if not found:
            raise UserError(f"run={run_dir}: not a train run directory (no .hydra/config.yaml)")
        from .checkpoint import load_checkpoint

        cfg_path = found[0]
        cfg = OmegaConf.create(load_checkpoint(cfg_path)["config_yaml"])
    if not isinstance(cfg, DictConfig) or "coronagraph" not in cfg or "ncpa" not in cfg:
        raise UserError(f"{cfg_path}: not a po4ncpa train config (no coronagraph / ncpa sections)")
    return cfg


def evaluation_config(run_cfg: DictConfig, composed: DictConfig, overrides: Sequence[str] = ()) -> DictConfig:
    """The config an evaluation runs with: the run's config, the command-line ``overrides``.

    ``composed`` is the composed ``evaluate`` config (it holds the overridden values, typed, and
    the ``eval`` / ``evaluate`` / ``run`` sections). A group override (``coronagraph=vvc``)
    replaces the run's whole section; a key override (``sim.engine=torch``) that one key
    (``~key`` deletions are refused). ``experiment=`` and ``hydra...`` overrides never touch the
    run's system.
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser

    cfg = OmegaConf.create(OmegaConf.to_container(run_cfg, resolve=True))
    try:
        parsed = OverridesParser.create().parse_overrides(list(overrides))
    except Exception as exc:
        raise ConfigError(str(exc).strip().splitlines()[0]) from None
    for ov in parsed:
        key = ov.key_or_group
        top = key.split(".")[0].split("/")[0]
        if top in EVAL_KEYS or top in ("hydra", "experiment") or key.startswith("hydra/"):
            continue
        if ov.is_delete():
            raise ConfigError(f"~{key}: deleting keys of the run's config is not supported; override the value instead")
        value = OmegaConf.select(composed, key.replace("/", "."), throw_on_missing=False)
        if isinstance(value, DictConfig):
            value = OmegaConf.to_container(value, resolve=True)
        OmegaConf.update(cfg, key.replace("/", "."), value, merge=False, force_add=True)
    for key in ("eval", "evaluate"):
        cfg[key] = OmegaConf.to_container(composed[key], resolve=True)
    run = OmegaConf.select(composed, "run", throw_on_missing=False)
    cfg.run = None if run is None else str(run)
    user_keys = {ov.key_or_group for ov in parsed}
    if cfg.evaluate.get("engine") is not None and not ({"sim.engine", "sim"} & user_keys):
        cfg.sim.engine = cfg.evaluate.engine  # an explicit sim.engine= wins
    validate(cfg, EXTRA_CHECKS)
    return cfg


@dataclass(frozen=True)
class Protocol:
    """The evaluation protocol: ``episodes`` x ``steps`` frames, frames ``t < discard`` dropped."""

    mode: str
    episodes: int
    steps: int
    discard: int
    seed: int
    first_episode: int

    @classmethod
    def from_config(cls, cfg: DictConfig) -> "Protocol":
        mode = str(cfg.ncpa.mode)
        p = cfg.eval[mode]
        seed = int(cfg.seed if cfg.eval.seed is None else cfg.eval.seed)
        return cls(mode, int(p.episodes), int(p.steps), int(p.discard), seed, int(cfg.eval.first_episode))

    @property
    def episode_indices(self) -> list[int]:
        return [self.first_episode + k for k in range(self.episodes)]


# --------------------------------------------------------------------------------------------
# Controllers
# --------------------------------------------------------------------------------------------
def checkpoint_path(run_dir: Path, which: str) -> Path:
    """``best`` | ``latest`` -> ``<run>/checkpoints/<which>.pt``; anything else is a path."""
    from .checkpoint import checkpoint_dir

    if which in ("best", "latest"):
        return checkpoint_dir(run_dir) / f"{which}.pt"
    return Path(which)


def load_trained_agent(run_dir: Path, cfg: DictConfig, spec, device, which: str):
    """``(agent, checkpoint path or None)``: the run's trained agent (``agent.name`` of the run).

    PO4NCPA comes from ``evaluate.checkpoint`` (``best`` by default; ``latest`` with a note when
    the run has no best checkpoint yet) in evaluation mode (no exploration). A baseline trained
    "agent" (``agent=open_loop`` and the like) has no checkpoint and is built from its config.
    :class:`UserError` when the checkpoint is missing.
    """
    from .agents import BASELINES, make_agent

    if cfg.agent.name in BASELINES:
        return make_agent(cfg.agent, spec, device=device, seed=int(cfg.seed)), None
    from .checkpoint import load_agent

    path = checkpoint_path(run_dir, which)
    latest = checkpoint_path(run_dir, "latest")
    if not path.is_file() and which == "best" and latest.is_file():
        # A run too short to have a best window (train.best_window post-warm-up episodes).
        print(f"po4ncpa evaluate: {path} does not exist (run too short for a best window); using {latest}",
              file=sys.stderr)
        path = latest
    if not path.is_file():
        hint = " (evaluate.checkpoint=latest picks latest.pt)" if which == "best" else ""
        raise UserError(f"run={run_dir}: no checkpoint {path}{hint}")
    return load_agent(path, spec, device=device), path


def controller_labels(cfg: DictConfig) -> list[str]:
    """Names of the evaluated controllers, in order: ``agent`` becomes the run's ``agent.name``.

    A run whose agent is itself a baseline is evaluated once under that name.
    """
    labels: list[str] = []
    for name in cfg.evaluate.controllers:
        label = str(cfg.agent.name) if name == "agent" else str(name)
        if label not in labels:
            labels.append(label)
    return labels


def build_controllers(run_dir: Path, cfg: DictConfig, spec, device) -> tuple[dict[str, Any], Optional[Path]]:
    """``({label: Agent}, checkpoint)`` for :func:`controller_labels`; the run's agent from its checkpoint."""
    from .agents import make_agent

    out: dict[str, Any] = {}
    checkpoint = None
    for label in controller_labels(cfg):
        if label == str(cfg.agent.name) and "agent" in cfg.evaluate.controllers:
            out[label], checkpoint = load_trained_agent(run_dir, cfg, spec, device, str(cfg.evaluate.checkpoint))
        else:
            agent_cfg = OmegaConf.create({"name": label, "gain": 1.0} if label == "fitting_delay" else {"name": label})
            out[label] = make_agent(agent_cfg, spec, device=device, seed=int(cfg.seed))
    return out, checkpoint


# --------------------------------------------------------------------------------------------
# Simulation
# --------------------------------------------------------------------------------------------
class RecordingEngine:
    """Wraps a propagation engine; keeps the last residual OPD and noise-free science images.

    The simulator calls ``science_images(residual)`` once per :meth:`Simulator.observe`; the
    evaluation reads ``last_residual`` ``(B, npix)`` metres and ``last_images`` ``(B, ny, nx)``
    photons (noise-free, no background) from here. Everything else is the wrapped engine's.
    """

    def __init__(self, engine):
        self.engine = engine
        self.last_residual: Optional[np.ndarray] = None
        self.last_images: Optional[np.ndarray] = None

    def science_images(self, residual_opd):
        self.last_residual = residual_opd
        self.last_images = self.engine.science_images(residual_opd)
        return self.last_images

    def __getattr__(self, name):
        return getattr(self.engine, name)


def batch_episodes(cfg: DictConfig, protocol: Protocol) -> int:
    """Episodes simulated at once per controller."""
    return min(int(cfg.evaluate.batch_episodes), protocol.episodes)


def _numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _slice_info(info: dict, sl: slice) -> dict:
    return {k: v[sl] for k, v in info.items()}


def simulate(cfg: DictConfig, controllers: dict[str, Any], protocol: Protocol, sim,
             log=print) -> tuple[dict[str, list[dict]], np.ndarray]:
    """Run every controller on the protocol's episodes: ``({controller: [episode, ...]}, reference_psf)``.

    Each episode dict holds the storage layout's datasets (``images`` ``(T, ny, nx)`` float32,
    ``dm_coeffs`` / ``ncpa_coeffs`` ``(T, n)`` metres, ``strehl``, ``reward``, ``residual_rms``
    (metres), ``time`` (s), all ``(T,)``) and the noise-free images ``mean_psf`` /
    ``mean_image_noiseless`` (means over frames ``t >= discard``) and ``final_psf`` /
    ``final_image_noiseless`` (frame ``T - 1``), ``(ny, nx)`` photons. ``reference_psf``
    ``(ny, nx)`` photons: the unaberrated PSF from the same engine (the Strehl's denominator).
    """
    names = list(controllers)
    nc = len(names)
    nb = batch_episodes(cfg, protocol)
    if sim.num_envs != nc * nb:
        raise ValueError(f"simulator has {sim.num_envs} sub-environments; expected {nc} controllers x {nb} episodes")
    optics = sim.optics
    engine = RecordingEngine(sim.engine)
    sim.engine = engine
    reference_psf = _numpy(engine.psf_images(np.zeros((1, optics.pupil_grid.size))))[0].astype(float)
    T, d = protocol.steps, protocol.discard
    ny, nx = optics.image_shape
    n = optics.n_modes
    out: dict[str, list[dict]] = {name: [] for name in names}
    batches = [protocol.episode_indices[i:i + nb] for i in range(0, protocol.episodes, nb)]
    t_start = time.time()
    last_log = t_start
    every = float(cfg.evaluate.get("progress_every_s", 60) or 0)
    for bi, batch in enumerate(batches):
        # Sub-environment c * nb + j runs controller c on episode batch[j]; a short last batch
        # is padded by repeating its first episode (simulated, then dropped).
        padded = batch + [batch[0]] * (nb - len(batch))
        for c in range(nc):
            for j, ep in enumerate(padded):
                sim.reset_one(c * nb + j, protocol.seed, ep)
        B = nc * nb
        rec = {
            "images": np.empty((T, B, ny, nx), np.float32),
            "dm_coeffs": np.empty((T, B, n)), "ncpa_coeffs": np.empty((T, B, n)),
            "strehl": np.empty((T, B)), "reward": np.empty((T, B)), "residual_rms": np.empty((T, B)),
            "time": np.empty((T, B)),
        }
        sum_psf = np.zeros((B, ny, nx))
        sum_img = np.zeros((B, ny, nx))
        slices = [slice(c * nb, (c + 1) * nb) for c in range(nc)]
        obs = info = None
        for t in range(T):
            if t > 0:
                actions = np.concatenate([np.asarray(controllers[name].act(obs[sl], _slice_info(info, sl)), dtype=float)
                                          .reshape(nb, n) for name, sl in zip(names, slices)])
                sim.step_dm(actions)
            obs, reward, info = sim.observe()
            obs = _numpy(obs)
            info = {k: _numpy(v) for k, v in info.items()}
            if t == 0:
                for name, sl in zip(names, slices):
                    controllers[name].begin_episode(obs[sl], _slice_info(info, sl))
            rec["images"][t] = obs
            rec["reward"][t] = _numpy(reward)
            for key in ("dm_coeffs", "ncpa_coeffs", "strehl", "residual_rms", "time"):
                rec[key][t] = info[key]
            if t >= d:
                images = _numpy(engine.last_images)
                psf = _numpy(sim.engine.psf_images(engine.last_residual))
                sum_img += images
                sum_psf += psf
                if t == T - 1:
                    final_img, final_psf = images, psf
            now = time.time()
            if every and now - last_log >= every:
                log(f"po4ncpa evaluate: batch {bi + 1}/{len(batches)}, frame {t + 1}/{T}, {now - t_start:.0f} s")
                last_log = now
        for c, name in enumerate(names):
            for j, ep in enumerate(batch):
                b = c * nb + j
                episode = {key: np.ascontiguousarray(val[:, b]) for key, val in rec.items()}
                episode.update(
                    episode=int(ep), controller=name, seed=int(protocol.seed),
                    mean_psf=sum_psf[b] / (T - d), mean_image_noiseless=sum_img[b] / (T - d),
                    final_psf=np.asarray(final_psf[b], float), final_image_noiseless=np.asarray(final_img[b], float),
                )
                out[name].append(episode)
        log(f"po4ncpa evaluate: batch {bi + 1}/{len(batches)} done ({len(batch)} episodes x {nc} controllers, "
            f"{time.time() - t_start:.0f} s)")
    return out, reference_psf


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------
@contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """Turn SIGTERM into ``KeyboardInterrupt`` so temporary files are cleaned up on the way out."""
    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread (e.g. some launchers): leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def episode_file_name(controller: str) -> str:
    return f"episodes_{controller}.h5"


def build_summary(cfg: DictConfig, run_dir: Path, eval_dir: Path, protocol: Protocol, optics,
                  episodes: dict[str, list[dict]], reference_psf: np.ndarray, wall_time_s: float,
                  checkpoint: Optional[str]) -> dict[str, Any]:
    """``summary.json``: per-controller metrics and the evaluation's metadata (README documents keys)."""
    from .storage import package_versions

    def contrast(image):
        return raw_contrast(optics, image)

    noll = [int(j) for j in optics.noll_indices]
    return {
        "schema": SUMMARY_SCHEMA,
        "schema_version": SUMMARY_SCHEMA_VERSION,
        "created": datetime.now(timezone.utc).isoformat(),
        "run": str(Path(run_dir).resolve()),
        "eval_dir": str(eval_dir),
        "agent": str(cfg.agent.name),
        "checkpoint": checkpoint,
        "coronagraph": str(cfg.coronagraph.type),
        "ncpa_mode": str(cfg.ncpa.mode),
        "protocol": asdict(protocol),
        "seeds": {"seed": int(cfg.seed), "eval_seed": protocol.seed, "episodes": protocol.episode_indices},
        "noll_indices": noll,
        "radial_orders": [int(n) for n in radial_orders(noll)],
        "reference": {
            "offaxis_peak_photons": float(optics.offaxis_peak_photons),
            "psf_peak_photons": float(np.max(reference_psf)),
            "peak_rejection": float(optics.peak_rejection),
            "contrast_no_aberration": dict(zip(("separation_lambda_d", "raw_contrast"),
                                               ([float(v) for v in a] for a in contrast(optics.reference_image)))),
        },
        "controller_order": list(episodes),
        "files": {name: episode_file_name(name) for name in episodes},
        "controllers": {name: summarize_controller(eps, protocol.discard, reference_psf, contrast)
                        for name, eps in episodes.items()},
        "wall_time_s": float(wall_time_s),
        "config": OmegaConf.to_container(cfg, resolve=True),
        "packages": package_versions(),
    }


def write_outputs(eval_dir: Path, cfg: DictConfig, protocol: Protocol, episodes: dict[str, list[dict]],
                  summary: dict, overrides: Sequence[str] = ()) -> list[Path]:
    """Episode files first, then ``config.yaml``, ``overrides.yaml`` and ``summary.json`` (each atomic)."""
    from .storage import run_metadata, write_episodes, write_json_atomic, write_text_atomic

    attrs = run_metadata(cfg) | {"protocol": json.dumps(asdict(protocol)), "kind": "evaluation"}
    paths = []
    for name, eps in episodes.items():
        paths.append(write_episodes(eval_dir / episode_file_name(name), eps, attrs | {"controller": name}))
    paths.append(write_text_atomic(eval_dir / "config.yaml", to_yaml(cfg)))
    paths.append(write_text_atomic(eval_dir / "overrides.yaml", OmegaConf.to_yaml(OmegaConf.create(list(overrides)))))
    paths.append(write_json_atomic(eval_dir / "summary.json", summary))
    return paths


def evaluate(cfg: DictConfig, run_dir: Path, eval_dir: Path, overrides: Sequence[str] = (), log=print) -> dict[str, Any]:
    """Evaluate with the merged config ``cfg`` (see :func:`evaluation_config`); write ``eval_dir``.

    ``overrides`` (the command line's) are recorded in ``overrides.yaml``.
    """
    from .agents import AgentSpec
    from .devices import resolve_device
    from .optics import OpticalSystem
    from .sim import Simulator

    t0 = time.time()
    protocol = Protocol.from_config(cfg)
    optics = OpticalSystem.from_config(cfg)
    device = resolve_device(str(cfg.device))
    sim = Simulator(cfg, num_envs=len(controller_labels(cfg)) * batch_episodes(cfg, protocol), optics=optics)
    spec = AgentSpec.from_simulator(sim)
    with terminate_as_interrupt():
        controllers, checkpoint = build_controllers(run_dir, cfg, spec, device)
        log(f"po4ncpa evaluate: {cfg.coronagraph.type} {protocol.mode}, {protocol.episodes} episodes x {protocol.steps} "
            f"frames (first {protocol.discard} left out), controllers {', '.join(controllers)}, engine {cfg.sim.engine}")
        episodes, reference_psf = simulate(cfg, controllers, protocol, sim, log=log)
        summary = build_summary(cfg, run_dir, eval_dir, protocol, optics, episodes, reference_psf,
                                time.time() - t0, None if checkpoint is None else str(checkpoint))
        write_outputs(eval_dir, cfg, protocol, episodes, summary, overrides)
    return summary


def evaluate_run(run_dir, overrides: Sequence[str] = (), composed: Optional[DictConfig] = None,
                 log=print) -> tuple[Path, dict[str, Any]]:
    """``po4ncpa evaluate run=<run_dir> <overrides>`` from Python: ``(eval_dir, summary)``.

    ``composed``: the composed ``evaluate`` config when the caller has it (the CLI); otherwise it
    is composed here from ``overrides`` exactly as the CLI does. Writes the report unless
    ``evaluate.report=false``. On an interrupt (Ctrl-C, SIGTERM) nothing partial is left and
    an eval directory still empty is removed.
    """
    from .config import compose

    run_cfg = load_run_config(run_dir)
    if composed is None:
        composed = compose("evaluate", [o for o in overrides if not o.startswith("run=")] + [f"run={run_dir}"])
    cfg = evaluation_config(run_cfg, composed, overrides)
    run_dir = Path(str(run_dir))
    eval_dir = new_eval_dir(run_dir)
    try:
        summary = evaluate(cfg, run_dir, eval_dir, overrides=overrides, log=log)
    except BaseException:
        for d in (eval_dir, eval_dir.parent):  # <run>/eval/<time>, then <run>/eval, if left empty
            if d.is_dir() and not any(d.iterdir()):
                d.rmdir()
        raise
    if cfg.evaluate.report:
        from .report import write_report

        write_report(eval_dir)
    return eval_dir, summary


def run(cfg: DictConfig) -> dict[str, Any]:
    """Entry point of ``po4ncpa evaluate`` (a Hydra task): user mistakes exit 2 with one line."""
    from .cli import fail

    try:
        return _run(cfg)
    except (UserError, ConfigError) as exc:
        # Also when the CLI runs as ``python -m po4ncpa_cli.cli``, whose own UserError class is
        # ``__main__.UserError``, not this one.
        fail(str(exc))


def _run(cfg: DictConfig) -> dict[str, Any]:
    from hydra.core.hydra_config import HydraConfig

    run_value = OmegaConf.select(cfg, "run", throw_on_missing=False)
    load_run_config(run_value)  # one-line errors before anything else
    overrides = list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []
    try:
        eval_dir, summary = evaluate_run(run_value, overrides, composed=cfg)
    except KeyboardInterrupt:
        print("po4ncpa evaluate: interrupted; no partial file was left", file=sys.stderr)
        sys.exit(130)
    print_summary(summary)
    print(f"po4ncpa evaluate: summary {eval_dir / 'summary.json'}")
    if (eval_dir / "report.md").is_file():
        print(f"po4ncpa evaluate: report {eval_dir / 'report.md'}")
    return summary


def print_summary(summary: dict) -> None:
    for name, s in summary["controllers"].items():
        print(f"  {name:<14} Strehl {s['strehl_percent']:.2f} % (median instantaneous {s['strehl_median_percent']:.2f} %), "
              f"median RMSE {s['median_rmse_nm']:.1f} +- {s['rmse_std_nm']:.1f} nm", file=sys.stdout)
