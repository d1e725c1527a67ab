"""The paper's evaluation protocol (Sec. 3): a trained agent and the baselines on the same screens.

Episode ``k`` of every controller is episode ``protocol.first_episode + k`` of seed
``protocol.seed``, so all face the same NCPA screens and photon-noise seeds
(:func:`po4ncpa_cli.ncpa.screens.episode_seed`). Frame 0 of an episode is taken with a flat DM;
the command computed from frame ``t`` acts on frame ``t + 1``; frames ``t < protocol.discard``
are left out of every metric. All controllers and several episodes run at once in one batched
:class:`~po4ncpa_cli.sim.simulator.Simulator`, through the package's one episode loop
(:func:`po4ncpa_cli.runner.run_controllers`).

:func:`evaluate` simulates everything first and then writes ``eval_dir`` (episode files,
``config.yaml``, ``overrides.yaml``, ``summary.json``), each file atomically, so an interrupted
evaluation leaves no partial file and no summary. ``po4ncpa evaluate``
(:mod:`po4ncpa_cli.commands.evaluate`) and ``make bench-learning`` both call it.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
from omegaconf import DictConfig, OmegaConf

from .agents import BASELINES, AgentSpec, make_agent, make_baseline
from .config import to_yaml
from .devices import resolve_device
from .errors import UserError
from .io.checkpoint import checkpoint_dir, load_agent
from .io import summary as summary_layout
from .io.storage import package_versions, run_metadata, write_episodes, write_json_atomic, write_text_atomic
from .metrics import radial_orders, raw_contrast, summarize_controller
from .optics.system import OpticalSystem
from .runner import run_controllers
from .sim.simulator import Simulator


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
    if which in ("best", "latest"):
        return checkpoint_dir(run_dir) / f"{which}.pt"
    return Path(which)


def load_trained_agent(run_dir: Path, cfg: DictConfig, spec, device, which: str, run_cfg: DictConfig):
    """``(agent, checkpoint path or None)``: the run's trained agent (``agent.name`` of the run).

    PO4NCPA comes from ``evaluate.checkpoint`` (``best`` by default; ``latest`` with a note when
    the run has no best checkpoint yet) in evaluation mode (no exploration). A baseline trained
    "agent" (``agent=open_loop`` and the like) has no checkpoint and is built from its config.
    :class:`UserError` when the checkpoint is missing or was trained on another system than the
    run's own config ``run_cfg`` records (command-line overrides aside).
    """
    if cfg.agent.name in BASELINES:
        return make_agent(cfg.agent, spec, device=device, seed=int(cfg.seed)), None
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
    return load_agent(path, spec, device=device, system=run_cfg), path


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


def build_controllers(run_dir: Path, cfg: DictConfig, spec, device,
                      run_cfg: DictConfig) -> tuple[dict[str, Any], Optional[Path]]:
    """``({label: Agent}, checkpoint)`` for :func:`controller_labels`: the run's agent from its
    checkpoint (which must match the system of ``run_cfg``, the run's own config), each baseline
    with its own ``conf/agent/<name>.yaml``."""
    out: dict[str, Any] = {}
    checkpoint = None
    for label in controller_labels(cfg):
        if label == str(cfg.agent.name) and "agent" in cfg.evaluate.controllers:
            out[label], checkpoint = load_trained_agent(run_dir, cfg, spec, device, str(cfg.evaluate.checkpoint), run_cfg)
        else:
            out[label] = make_baseline(label, spec)
    return out, checkpoint


# --------------------------------------------------------------------------------------------
# Simulation
# --------------------------------------------------------------------------------------------
def batch_episodes(cfg: DictConfig, protocol: Protocol) -> int:
    """Episodes simulated at once per controller."""
    return min(int(cfg.evaluate.batch_episodes), protocol.episodes)


def _numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


class NoiselessImages:
    """Frame hook of :func:`~po4ncpa_cli.runner.run_controllers`: per sub-environment, the sums over
    the frames ``t >= discard`` and the last frame of the noise-free science image and of the
    non-coronagraphic PSF, ``(B, ny, nx)`` photons; and a progress line every ``every_s`` seconds."""

    def __init__(self, discard: int, frames: int, n_controllers: int, log=print, every_s: float = 60.0):
        self.discard, self.frames, self.nc, self.log, self.every_s = discard, frames, n_controllers, log, every_s
        self.batches: list[dict[str, np.ndarray]] = []
        self.t_start = self.last_log = time.time()

    def start_batch(self, index: int, n_batches: int, episodes: Sequence[int]) -> None:
        self.index, self.n_batches, self.n_episodes = index, n_batches, len(episodes)
        self.sum_img = self.sum_psf = self.final_img = self.final_psf = None

    def frame(self, t: int, sim) -> None:
        if t >= self.discard:
            images = _numpy(sim.last_noiseless)
            psf = _numpy(sim.engine.psf_images(sim.last_residual))
            if self.sum_img is None:
                self.sum_img, self.sum_psf = np.zeros(images.shape), np.zeros(psf.shape)
            self.sum_img += images
            self.sum_psf += psf
            if t == self.frames - 1:
                self.final_img, self.final_psf = images, psf
        now = time.time()
        if self.every_s and now - self.last_log >= self.every_s:
            self.log(f"po4ncpa evaluate: batch {self.index + 1}/{self.n_batches}, frame {t + 1}/{self.frames}, "
                     f"{now - self.t_start:.0f} s")
            self.last_log = now

    def end_batch(self) -> None:
        n = self.frames - self.discard
        self.batches.append({"mean_psf": self.sum_psf / n, "mean_image_noiseless": self.sum_img / n,
                             "final_psf": np.asarray(self.final_psf, float),
                             "final_image_noiseless": np.asarray(self.final_img, float)})
        self.log(f"po4ncpa evaluate: batch {self.index + 1}/{self.n_batches} done ({self.n_episodes} episodes x "
                 f"{self.nc} controllers, {time.time() - self.t_start:.0f} s)")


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
    nc, nb = len(names), batch_episodes(cfg, protocol)
    if sim.num_envs != nc * nb:
        raise ValueError(f"simulator has {sim.num_envs} sub-environments; expected {nc} controllers x {nb} episodes")
    reference_psf = _numpy(sim.engine.psf_images(np.zeros((1, sim.optics.pupil_grid.size))))[0].astype(float)
    hook = NoiselessImages(protocol.discard, protocol.steps, nc, log, float(cfg.evaluate.get("progress_every_s", 60) or 0))
    results = run_controllers(sim, controllers, protocol.seed, protocol.episode_indices, protocol.steps - 1, hook=hook)
    out: dict[str, list[dict]] = {}
    for c, name in enumerate(names):
        res = results[name]
        out[name] = []
        for i, ep in enumerate(res["episode"]):
            images = hook.batches[i // nb]
            b = c * nb + i % nb
            episode = {key: np.ascontiguousarray(res[key][i]) for key in
                       ("images", "dm_coeffs", "ncpa_coeffs", "strehl", "reward", "residual_rms", "time")}
            episode.update(episode=int(ep), controller=name, seed=int(protocol.seed),
                           **{key: value[b] for key, value in images.items()})
            out[name].append(episode)
    return out, reference_psf


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------
def episode_file_name(controller: str) -> str:
    return f"episodes_{controller}.h5"


def build_summary(cfg: DictConfig, run_dir: Path, eval_dir: Path, protocol: Protocol, optics,
                  episodes: dict[str, list[dict]], reference_psf: np.ndarray, wall_time_s: float,
                  checkpoint: Optional[str]) -> dict[str, Any]:
    """``summary.json``: per-controller metrics and the evaluation's metadata (README documents keys)."""
    def contrast(image):
        return raw_contrast(optics, image)

    noll = [int(j) for j in optics.noll_indices]
    return {
        "schema": summary_layout.SCHEMA,
        "schema_version": summary_layout.SCHEMA_VERSION,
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
    attrs = run_metadata(cfg) | {"protocol": json.dumps(asdict(protocol)), "kind": "evaluation"}
    paths = []
    for name, eps in episodes.items():
        paths.append(write_episodes(eval_dir / episode_file_name(name), eps, attrs | {"controller": name}))
    paths.append(write_text_atomic(eval_dir / "config.yaml", to_yaml(cfg)))
    paths.append(write_text_atomic(eval_dir / "overrides.yaml", OmegaConf.to_yaml(OmegaConf.create(list(overrides)))))
    paths.append(write_json_atomic(eval_dir / "summary.json", summary))
    return paths


def evaluate(cfg: DictConfig, run_cfg: DictConfig, run_dir: Path, eval_dir: Path, overrides: Sequence[str] = (),
             log=print) -> tuple[dict[str, Any], dict[str, list[dict]]]:
    """Evaluate with the merged config ``cfg`` (``eval``, ``evaluate`` sections included) the
    run in ``run_dir`` whose own config is ``run_cfg``; write ``eval_dir``; return ``(summary,
    {controller: episodes})``. ``overrides`` (the command line's) are recorded in
    ``overrides.yaml``."""
    t0 = time.time()
    protocol = Protocol.from_config(cfg)
    optics = OpticalSystem.from_config(cfg)
    device = resolve_device(str(cfg.device))
    sim = Simulator(cfg, num_envs=len(controller_labels(cfg)) * batch_episodes(cfg, protocol), optics=optics)
    spec = AgentSpec.from_simulator(sim)
    controllers, checkpoint = build_controllers(run_dir, cfg, spec, device, run_cfg)
    log(f"po4ncpa evaluate: {cfg.coronagraph.type} {protocol.mode}, {protocol.episodes} episodes x {protocol.steps} "
        f"frames (first {protocol.discard} left out), controllers {', '.join(controllers)}, engine {cfg.sim.engine}")
    episodes, reference_psf = simulate(cfg, controllers, protocol, sim, log=log)
    summary = build_summary(cfg, run_dir, eval_dir, protocol, optics, episodes, reference_psf,
                            time.time() - t0, None if checkpoint is None else str(checkpoint))
    write_outputs(eval_dir, cfg, protocol, episodes, summary, overrides)
    return summary, episodes
