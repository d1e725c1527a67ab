"""The paper's evaluation protocol (Sec. 3): a trained agent and the baselines on the same screens.

Episode ``k`` of every controller is episode ``protocol.first_episode + k`` of seed
``protocol.seed``, so all face the same NCPA screens and photon-noise seeds
(:func:`po4ncpa_cli.ncpa.screens.episode_seed`). Frame 0 of an episode is taken with a flat DM;
the command computed from frame ``t`` acts on frame ``t + 1``; frames ``t < protocol.discard``
are left out of every metric. All controllers and several episodes run at once in one batched
:class:`~po4ncpa_cli.sim.simulator.Simulator`, through the package's one episode loop
(:func:`po4ncpa_cli.runner.run_controllers`).

:func:`evaluate` writes ``eval_dir`` batch by batch: ``config.yaml`` and ``overrides.yaml`` first,
then each batch of episodes as soon as it is simulated (``partial/batch_<NNNNN>_<controller>.h5``),
and at the end the episode files ``episodes_<controller>.h5`` (the batches in order) and
``summary.json``, after which ``partial/`` is removed. Every file is written atomically, so a
reader never sees a half-written one. An evaluation interrupted at any point (Ctrl-C, SIGTERM,
SIGKILL, a job's time limit) keeps its finished batches: run it again into the same directory
(``evaluate.out_dir=<eval dir>``) and it resumes at the first missing batch, with the same config
and the same checkpoint (both checked), and ends with the files an uninterrupted evaluation writes
(their attributes and the summary carry the config recorded at the start). Each batch depends on
its own episodes only (per-episode seeds; controllers reset at every episode), so where it stopped
does not change any figure; the one exception, an agent with ``agent.dither_std > 0`` (its dither
draws from one stream across batches), is refused a resume. Memory holds one batch, then one
controller's episodes while its file is assembled. ``po4ncpa evaluate``
(:mod:`po4ncpa_cli.commands.evaluate`) and ``make bench-learning`` both call it.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator, Optional, Sequence

import numpy as np
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from .agents import UNTRAINED, AgentSpec, make_agent, make_baseline
from .agents.settings import Po4ncpaSettings
from .config import recorded_config, to_yaml
from .devices import resolve_device
from .errors import UserError, first_line
from .evaluation_settings import EvalSettings, EvaluateSettings
from .io.checkpoint import checkpoint_dir, load_agent
from .io import summary as summary_layout
from .io.resume import config_differences
from .io.storage import (package_versions, read_attrs, read_episodes, run_metadata,
                         write_episodes, write_json_atomic, write_text_atomic)
from .metrics import radial_orders, raw_contrast, region_contrast, summarize_controller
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
        ev = EvalSettings.from_config(cfg.eval, "eval")
        p = ev.dynamic if mode == "dynamic" else ev.static
        seed = int(cfg.seed) if ev.seed is None else ev.seed
        return cls(mode, p.episodes, p.steps, p.discard, seed, ev.first_episode)

    @property
    def episode_indices(self) -> list[int]:
        return [self.first_episode + k for k in range(self.episodes)]


def evaluate_settings(cfg: DictConfig) -> EvaluateSettings:
    """The ``evaluate`` section of an evaluation's config as its typed record."""
    return EvaluateSettings.from_config(cfg.evaluate, "evaluate")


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
    if cfg.agent.name in UNTRAINED:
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

    A run whose agent is itself a baseline is evaluated once under that name. Without a trained
    run (``run=none``, ``cfg.run`` None) ``agent`` is left out unless it needs no training.
    """
    labels: list[str] = []
    for name in evaluate_settings(cfg).controllers:
        if name == "agent" and cfg.get("run") is None and str(cfg.agent.name) not in UNTRAINED:
            continue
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
    settings = evaluate_settings(cfg)
    for label in controller_labels(cfg):
        if label == str(cfg.agent.name) and "agent" in settings.controllers:
            out[label], checkpoint = load_trained_agent(run_dir, cfg, spec, device, settings.checkpoint, run_cfg)
        else:
            out[label] = make_baseline(label, spec, device=device, seed=int(cfg.seed))
    return out, checkpoint


# --------------------------------------------------------------------------------------------
# Simulation
# --------------------------------------------------------------------------------------------
def batch_episodes(cfg: DictConfig, protocol: Protocol) -> int:
    """Episodes simulated at once per controller."""
    return min(evaluate_settings(cfg).batch_episodes, protocol.episodes)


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
        self.index, self.n_batches = 0, 1

    def begin(self, index: int, n_batches: int) -> None:
        """The protocol's batch ``index`` of ``n_batches`` comes next (for the progress lines)."""
        self.index, self.n_batches = index, n_batches

    def start_batch(self, index: int, n_batches: int, episodes: Sequence[int]) -> None:
        self.n_episodes = len(episodes)
        self.sum_img = self.sum_psf = self.final_img = self.final_psf = None

    def frame(self, t: int, sim) -> None:
        if t >= self.discard:
            images = _numpy(sim.last_noiseless)
            psf = sim.last_psf_images()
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


def reference_psf_of(sim) -> np.ndarray:
    """The unaberrated PSF ``(ny, nx)`` photons from the simulator's engine (the Strehl's denominator)."""
    return _numpy(sim.engine.psf_images(np.zeros((1, sim.optics.pupil_grid.size))))[0].astype(float)


def episode_batches(cfg: DictConfig, protocol: Protocol) -> list[list[int]]:
    """The protocol's episode indices in the batches they are simulated in (``evaluate.batch_episodes``)."""
    nb, eps = batch_episodes(cfg, protocol), protocol.episode_indices
    return [eps[i:i + nb] for i in range(0, len(eps), nb)]


def simulate_batches(cfg: DictConfig, controllers: dict[str, Any], protocol: Protocol, sim, log=print,
                     skip: Sequence[int] = ()) -> Iterator[tuple[int, dict[str, list[dict]]]]:
    """Run every controller on the protocol's episodes, one batch at a time (those not in ``skip``):
    yields ``(batch index, {controller: [episode, ...]})``.

    Each episode dict holds the storage layout's datasets (``images`` ``(T, ny, nx)`` float32,
    ``dm_coeffs`` / ``ncpa_coeffs`` ``(T, n)`` metres, ``strehl``, ``reward``, ``residual_rms``
    (metres), ``time`` (s), all ``(T,)``) and the noise-free images ``mean_psf`` /
    ``mean_image_noiseless`` (means over frames ``t >= discard``) and ``final_psf`` /
    ``final_image_noiseless`` (frame ``T - 1``), ``(ny, nx)`` photons.
    """
    names = list(controllers)
    nc, nb = len(names), batch_episodes(cfg, protocol)
    if sim.num_envs != nc * nb:
        raise ValueError(f"simulator has {sim.num_envs} sub-environments; expected {nc} controllers x {nb} episodes")
    batches = episode_batches(cfg, protocol)
    hook = NoiselessImages(protocol.discard, protocol.steps, nc, log, evaluate_settings(cfg).progress_every_s or 0.0)
    for bi, batch in enumerate(batches):
        if bi in skip:
            continue
        hook.begin(bi, len(batches))
        results = run_controllers(sim, controllers, protocol.seed, batch, protocol.steps - 1, hook=hook)
        images = hook.batches.pop()
        out: dict[str, list[dict]] = {}
        for c, name in enumerate(names):
            res = results[name]
            out[name] = []
            for i, ep in enumerate(res["episode"]):
                episode = {key: np.ascontiguousarray(res[key][i]) for key in
                           ("images", "dm_coeffs", "ncpa_coeffs", "strehl", "reward", "residual_rms", "time")}
                episode.update(episode=int(ep), controller=name, seed=int(protocol.seed),
                               **{key: value[c * nb + i] for key, value in images.items()})
                if "commands" in res:  # a DM gain error: actions are the commands, dm_coeffs the DM's shape
                    episode["actions"] = np.ascontiguousarray(res["commands"][i][1:])
                out[name].append(episode)
        yield bi, out


def simulate(cfg: DictConfig, controllers: dict[str, Any], protocol: Protocol, sim,
             log=print) -> tuple[dict[str, list[dict]], np.ndarray]:
    """All of :func:`simulate_batches` in memory: ``({controller: [episode, ...]}, reference_psf)``
    (``reference_psf`` from :func:`reference_psf_of`)."""
    out: dict[str, list[dict]] = {name: [] for name in controllers}
    for _, batch in simulate_batches(cfg, controllers, protocol, sim, log=log):
        for name, eps in batch.items():
            out[name] += eps
    return out, reference_psf_of(sim)


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------
def episode_file_name(controller: str) -> str:
    return f"episodes_{controller}.h5"


#: The folder of an evaluation directory holding its finished batches until the end.
PARTS_DIR = "partial"
#: Keys of the evaluation config that may change when an interrupted evaluation is resumed (what
#: is printed and where it is written); everything else, the run and the device included, must
#: be the same, and so must the checkpoint's content (its SHA-256, recorded in every batch file).
RESUME_MAY_CHANGE = ("evaluate.report", "evaluate.progress_every_s", "evaluate.out_dir")


def evaluation_differences(saved: DictConfig, cfg: DictConfig) -> list[tuple[str, Any, Any]]:
    """``(key, saved, new)`` for every key two evaluation configs differ in, :data:`RESUME_MAY_CHANGE` aside."""
    return [d for d in config_differences(saved, cfg)
            if not any(d[0] == k or d[0].startswith(k + ".") for k in RESUME_MAY_CHANGE)]


def part_path(eval_dir: Path, batch: int, controller: str) -> Path:
    return Path(eval_dir) / PARTS_DIR / f"batch_{batch:05d}_{controller}.h5"


def check_batch(path: Path, record_yaml: str, controller: str, batch: int, episodes: Sequence[int],
                checkpoint_sha256: str) -> None:
    """A finished batch file found on resume belongs to this evaluation: the same recorded config
    (``config_yaml``; :data:`RESUME_MAY_CHANGE` aside), controller, batch index, episode indices and checkpoint (SHA-256). One-line
    :class:`UserError` naming the file, what differs and how to remove it otherwise (a batch copied
    in from another evaluation, another seed's, a duplicate under another index), so nothing foreign
    is ever merged."""
    try:
        attrs = read_attrs(path)
    except UserError as exc:
        raise UserError(f"{exc}; remove it (rm '{path}') and run the same command again") from None
    found = [("controller", attrs.get("controller"), controller), ("batch", attrs.get("batch"), batch)]
    if "episodes" in attrs:  # follows from the config and the batch index; not in files written before 2026-12-18
        found.append(("episodes", attrs["episodes"], json.dumps([int(e) for e in episodes])))
    what = next(((k, was, now) for k, was, now in found if str(was) != str(now)), None)
    if what is None:
        try:
            diff = evaluation_differences(recorded_config(str(attrs.get("config_yaml"))), recorded_config(record_yaml))
        except Exception:  # not a config at all
            diff = [("config", "unreadable", "this evaluation's")]
        what = diff[0] if diff else None
    if what is None and str(attrs.get("checkpoint_sha256")) != checkpoint_sha256:
        what = ("checkpoint SHA-256", attrs.get("checkpoint_sha256"), checkpoint_sha256)
    if what is not None:
        key, was, now = what
        raise UserError(f"{path} is not a batch of this evaluation ({key} {was!r}, here {now!r}): remove it "
                        f"(rm '{path}') and run the same command again to evaluate that batch anew")


def build_summary(cfg: DictConfig, run_dir: Path, eval_dir: Path, protocol: Protocol, optics,
                  controllers: dict[str, dict], reference_psf: np.ndarray, wall_time_s: float,
                  checkpoint: Optional[str]) -> dict[str, Any]:
    """``summary.json``: per-controller metrics ``controllers`` (:func:`~po4ncpa_cli.metrics.summarize_controller`
    entries, in order) and the evaluation's metadata (README documents keys)."""
    noll = [int(j) for j in optics.noll_indices]
    sep, con = raw_contrast(optics, optics.reference_image)
    return {
        "schema": summary_layout.SCHEMA,
        "schema_version": summary_layout.SCHEMA_VERSION,
        "created": datetime.now(timezone.utc).isoformat(),
        "run": None if cfg.get("run") is None else str(Path(run_dir).resolve()),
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
            "contrast_no_aberration": {"separation_lambda_d": [float(v) for v in sep],
                                       "raw_contrast": [float(v) for v in con]},
        },
        "controller_order": list(controllers),
        "files": {name: episode_file_name(name) for name in controllers},
        "controllers": controllers,
        "wall_time_s": float(wall_time_s),
        "config": OmegaConf.to_container(cfg, resolve=True),
        "packages": package_versions(),
    }


def prepare_eval_dir(eval_dir: Path, cfg: DictConfig, overrides: Sequence[str]) -> tuple[list[int], DictConfig]:
    """Start ``eval_dir`` (``overrides.yaml``, then ``config.yaml``), or find what an interrupted
    evaluation of the same config left there: ``(indices of its finished batches, the config it
    recorded)``. The recorded config is what the final files and the summary carry, so a resumed
    evaluation writes what an uninterrupted one would.

    :class:`UserError` (one line, nothing touched) for a directory that holds a finished
    evaluation, another evaluation's config, or files that are not an evaluation's."""
    eval_dir.mkdir(parents=True, exist_ok=True)
    recorded = eval_dir / "config.yaml"
    if (eval_dir / "summary.json").exists():
        shutil.rmtree(eval_dir / PARTS_DIR, ignore_errors=True)  # a kill between the summary and this cleanup
        raise UserError(f"{eval_dir} holds a finished evaluation (summary.json): choose another evaluate.out_dir")
    for stale in list(eval_dir.glob("*.tmp-*")) + list((eval_dir / PARTS_DIR).glob("*.tmp-*")):
        stale.unlink(missing_ok=True)
    if not recorded.is_file():
        # config.yaml is written last: a directory holding only overrides.yaml was never started.
        if any(p.name not in ("eval.lock", "overrides.yaml") for p in eval_dir.iterdir()):
            raise UserError(f"{eval_dir} is not empty and holds no evaluation (no config.yaml): choose another "
                            "evaluate.out_dir")
        write_text_atomic(eval_dir / "overrides.yaml", OmegaConf.to_yaml(OmegaConf.create(list(overrides))))
        write_text_atomic(recorded, to_yaml(cfg))
        return [], cfg
    try:
        saved = recorded_config(recorded)
    except Exception as exc:  # YAML errors come in several types
        raise UserError(f"{recorded}: unreadable config ({first_line(exc)})") from None
    diff = evaluation_differences(saved, cfg)
    if diff:
        key, was, now = diff[0]
        raise UserError(f"{eval_dir} holds an interrupted evaluation with {key}={was!r}, not {now!r}: resume it with "
                        "the same overrides, or choose another evaluate.out_dir")
    names = controller_labels(cfg)
    n_batches = len(episode_batches(cfg, Protocol.from_config(cfg)))
    done = [i for i in range(n_batches) if all(part_path(eval_dir, i, name).is_file() for name in names)]
    if (done and "agent" in evaluate_settings(cfg).controllers and cfg.agent.name == "po4ncpa"
            and Po4ncpaSettings.from_config(cfg.agent, "agent").dither_std > 0):
        raise UserError(f"{eval_dir}: an evaluation of an agent with agent.dither_std > 0 cannot be resumed (its "
                        "dither draws from one random stream across batches); evaluate again into another "
                        "evaluate.out_dir")
    return done, saved


def file_sha256(path: Optional[Path]) -> str:
    """SHA-256 of a file (a checkpoint), or ``"none"`` for a controller without one."""
    import hashlib

    if path is None:
        return "none"
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def evaluate(cfg: DictConfig, run_cfg: DictConfig, run_dir: Path, eval_dir: Path, overrides: Sequence[str] = (),
             log=print) -> dict[str, Any]:
    """Evaluate with the merged config ``cfg`` (``eval``, ``evaluate`` sections included) the
    run in ``run_dir`` whose own config is ``run_cfg``; write ``eval_dir`` batch by batch (or
    resume what an interrupted evaluation of the same config left there); return the summary.
    ``overrides`` (the command line's) are recorded in ``overrides.yaml``."""
    t0 = time.time()
    protocol = Protocol.from_config(cfg)
    optics = OpticalSystem.from_config(cfg)
    device = resolve_device(str(cfg.device))
    sim = Simulator(cfg, num_envs=len(controller_labels(cfg)) * batch_episodes(cfg, protocol), optics=optics)
    spec = AgentSpec.from_simulator(sim)
    controllers, checkpoint = build_controllers(run_dir, cfg, spec, device, run_cfg)
    done, record = prepare_eval_dir(eval_dir, cfg, overrides)
    n_batches = len(episode_batches(cfg, protocol))
    sha = file_sha256(checkpoint)
    first = next(iter(controllers))
    batches = episode_batches(cfg, protocol)
    attrs = run_metadata(record, optics) | {"protocol": json.dumps(asdict(protocol)), "kind": "evaluation"}
    if done and str(read_attrs(part_path(eval_dir, done[0], first)).get("checkpoint_sha256")) != sha:
        raise UserError(f"{eval_dir}: its finished batches were evaluated with another checkpoint than "
                        f"{checkpoint} (SHA-256 differs): evaluate again into another evaluate.out_dir")
    for i in done:
        for name in controllers:
            check_batch(part_path(eval_dir, i, name), attrs["config_yaml"], name, i, batches[i], sha)
    log(f"po4ncpa evaluate: {cfg.coronagraph.type} {protocol.mode}, {protocol.episodes} episodes x {protocol.steps} "
        f"frames (first {protocol.discard} left out), controllers {', '.join(controllers)}, engine {cfg.sim.engine}"
        + (f"; resuming {eval_dir}: {len(done)} of {n_batches} batches done" if done else ""))
    # Wall time: this process's, plus the batches an interrupted evaluation had finished.
    earlier_s = sum(float(read_attrs(part_path(eval_dir, i, first))["batch_wall_time_s"]) for i in done)
    # A tqdm bar over the batches on a terminal (the progress lines then print above it).
    bar = tqdm(total=n_batches, initial=len(done), unit="batch", desc="po4ncpa evaluate",
               disable=not sys.stderr.isatty(), dynamic_ncols=True)
    batch_log = tqdm.write if not bar.disable and log is print else log
    # The batch files are the evaluation's own, assembled into the episode files at the end: they
    # carry the system's scalars, not its /system arrays (the mode basis alone is 4.3 MB at N = 128).
    batch_attrs = {key: value for key, value in attrs.items() if key != "system"}
    t_batch = time.time()
    with bar:
        for i, batch in simulate_batches(cfg, controllers, protocol, sim, log=batch_log, skip=done):
            for name, eps in batch.items():
                write_episodes(part_path(eval_dir, i, name), eps,
                               batch_attrs | {"controller": name, "batch": i, "batch_wall_time_s": time.time() - t_batch,
                                        "episodes": json.dumps(batches[i]), "checkpoint_sha256": sha})
            bar.update(1)
            t_batch = time.time()
    reference_psf = reference_psf_of(sim)
    entries = {}
    for name in controllers:  # one controller's episodes in memory at a time
        eps = [ep for i in range(n_batches) for ep in read_episodes(part_path(eval_dir, i, name))[0]]
        write_episodes(eval_dir / episode_file_name(name), eps, attrs | {"controller": name})
        entries[name] = summarize_controller(eps, protocol.discard, reference_psf, lambda im: raw_contrast(optics, im))
        if sim.reward_mask is not None:  # the dark-hole reward: the region's mean raw contrast
            mean_image = np.mean([ep["mean_image_noiseless"] for ep in eps], axis=0)
            entries[name]["dark_hole_contrast"] = region_contrast(mean_image, sim.reward_mask, optics.offaxis_peak_photons)
        del eps
    summary = build_summary(record, run_dir, eval_dir, protocol, optics, entries, reference_psf,
                            time.time() - t0 + earlier_s, None if checkpoint is None else str(checkpoint))
    write_json_atomic(eval_dir / "summary.json", summary)
    shutil.rmtree(eval_dir / PARTS_DIR, ignore_errors=True)
    return summary
