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
import re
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
from .agents.settings import AGENT_CHECKS, PhaseDiversitySettings, Po4ncpaSettings
from .config import compose, to_yaml, validate
from .config.budget import check_memory
from .config.checks import check_rows
from .config.sections import section
from .devices import resolve_device
from .errors import ConfigError, UserError, first_line, terminate_as_interrupt
from .evaluation_settings import EVALUATION_CHECKS, EvalSettings, EvaluateSettings
from .io.checkpoint import SYSTEM_SECTIONS, load_agent, load_checkpoint
from .io import summary as summary_layout
from .io.resume import config_differences, flock_dir, override_key, resolve_latest
from .io.run_dir import RecordedConfigError, checkpoint_path, config_path, read_config
from .io.storage import package_versions, read_attrs, read_episodes, run_metadata, write_episodes
from .io.files import TEMPORARY, file_sha256, matching_files, write_json_atomic, write_text_atomic
from .metrics import radial_orders, raw_contrast, region_contrast, summarize_controller
from .optics.system import OpticalSystem
from .report.markdown import write_report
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
#: Keys of the evaluation config that may change when an interrupted *evaluation* is resumed (what
#: is printed and where it is written); everything else, the run and the device included, must
#: be the same, and so must the checkpoint's content (its SHA-256, recorded in every batch file).
#: (What a resumed training may change is :data:`po4ncpa_cli.io.resume.TRAINING_MAY_CHANGE_ON_RESUME`.)
EVALUATION_MAY_CHANGE_ON_RESUME = ("evaluate.report", "evaluate.progress_every_s", "evaluate.out_dir")


def evaluation_differences(saved: DictConfig, cfg: DictConfig) -> list[tuple[str, Any, Any]]:
    """``(key, saved, new)`` for every key two evaluation configs differ in,
    :data:`EVALUATION_MAY_CHANGE_ON_RESUME` aside."""
    return [d for d in config_differences(saved, cfg)
            if not any(d[0] == k or d[0].startswith(k + ".") for k in EVALUATION_MAY_CHANGE_ON_RESUME)]


def part_path(eval_dir: Path, batch: int, controller: str) -> Path:
    return Path(eval_dir) / PARTS_DIR / f"batch_{batch:05d}_{controller}.h5"


#: A finished batch's file in ``partial/`` (:func:`part_path`).
PART_FILE = re.compile(r"batch_\d{5,}_[A-Za-z0-9_-]+\.h5")
#: The temporary file of an evaluation's first records (overrides.yaml, config.yaml).
RECORD_TEMPORARY = re.compile(r"(overrides|config)\.yaml\.tmp-\d+")


def check_batch(path: Path, record_yaml: str, controller: str, batch: int, episodes: Sequence[int],
                checkpoint_sha256: str) -> None:
    """A finished batch file found on resume belongs to this evaluation: the same recorded config
    (``config_yaml``; :data:`EVALUATION_MAY_CHANGE_ON_RESUME` aside), controller, batch index, episode
    indices and checkpoint (SHA-256). One-line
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
            diff = evaluation_differences(read_config(str(attrs.get("config_yaml")), path, sections=()),
                                          read_config(record_yaml, "this evaluation's config", sections=()))
        except RecordedConfigError:  # not a config at all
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
    entries, in order) and the evaluation's metadata (docs/files.md documents the keys)."""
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
    parts = eval_dir / PARTS_DIR
    if (eval_dir / "summary.json").exists():
        if recorded.is_file() and parts.is_dir() and not parts.is_symlink() and all(
                PART_FILE.fullmatch(p.name) or TEMPORARY.fullmatch(p.name) for p in parts.iterdir()):
            shutil.rmtree(parts, ignore_errors=True)  # this evaluation's own, killed before its clean-up
        raise UserError(f"{eval_dir} holds a finished evaluation (summary.json): choose another evaluate.out_dir")
    if not recorded.is_file():
        # config.yaml is written last: a directory holding only overrides.yaml was never started;
        # a kill while it wrote its two records leaves their temporary files
        started = [p for p in eval_dir.iterdir() if p.name not in ("eval.lock", "overrides.yaml")]
        if set(started) - set(matching_files(eval_dir, RECORD_TEMPORARY)):
            raise UserError(f"{eval_dir} is not empty and holds no evaluation (no config.yaml): choose another "
                            "evaluate.out_dir")
        for p in started:
            p.unlink(missing_ok=True)
        write_text_atomic(eval_dir / "overrides.yaml", OmegaConf.to_yaml(OmegaConf.create(list(overrides))))
        write_text_atomic(recorded, to_yaml(cfg))
        return [], cfg
    saved = read_config(recorded, recorded, sections=())
    if parts.is_symlink():
        raise UserError(f"{parts} is a symbolic link; po4ncpa writes and cleans an evaluation's {PARTS_DIR}/ only "
                        "inside the evaluation (replace the link by the folder itself)")
    # what a killed writer of this evaluation left: its own temporary files, never through a link
    for stale in matching_files(eval_dir, TEMPORARY) + matching_files(parts, TEMPORARY):
        stale.unlink(missing_ok=True)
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


# --------------------------------------------------------------------------------------------
# The evaluation of a run: its config, its directory (po4ncpa evaluate, and from Python)
# --------------------------------------------------------------------------------------------
#: Top-level keys of the evaluate config that are the evaluation's own, never the run's.
EVAL_KEYS = ("run", "eval", "evaluate")


#: ``run=none``: no trained run; the untrained controllers on the composed system, written under
#: ``outputs/evaluate/<coronagraph>_<mode>/<time>/``.
NO_RUN = "none"


def is_no_run(value) -> bool:
    """``run=none``: an evaluation of the composed system without a trained run."""
    return value is not None and str(value).strip().lower() == NO_RUN


def new_eval_dir(parent: Path) -> Path:
    """A fresh ``<parent>/<time>`` (``_1``, ``_2``, ... appended if that second is taken), e.g.
    ``<run>/eval/<time>``."""
    base = Path(parent) / datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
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
#: The protocol's and the command's range rows, and the phase-diversity controller's settings
#: when it is the agent (``agent=phase_diversity``).
EXTRA_CHECKS = EVALUATION_CHECKS + PhaseDiversitySettings.checks("agent", lambda c: c.agent.name == "phase_diversity")


def load_run_config(run_dir) -> DictConfig:
    """The resolved config a train run saved; one-line :class:`UserError` otherwise.

    ``<run>/.hydra/config.yaml`` (Hydra's record of the job), or, for a run written elsewhere
    (``train.run_dir``), the config recorded in its checkpoint (``best.pt``, else ``latest.pt``),
    read by :func:`~po4ncpa_cli.io.run_dir.read_config` (its errors). Each section of the system
    (:data:`~po4ncpa_cli.io.checkpoint.SYSTEM_SECTIONS`) must be there, complete, resolvable and
    of the right types.
    """
    if run_dir is None or str(run_dir) in ("", "???", "None"):
        raise UserError("run= is required: the train run directory to evaluate, "
                        "e.g. po4ncpa evaluate run=outputs/train/svc_static/<time>")
    path = Path(str(run_dir))
    if not path.is_dir():
        raise UserError(f"run={run_dir}: no such directory")
    cfg_path = config_path(path)
    if cfg_path.is_file():
        cfg = read_config(cfg_path, cfg_path)
    else:
        found = [p for p in (checkpoint_path(path, "best"), checkpoint_path(path, "latest")) if p.is_file()]
        if not found:
            raise UserError(f"run={run_dir}: not a train run directory (no .hydra/config.yaml)")
        cfg_path = found[0]
        cfg = read_config(load_checkpoint(cfg_path)["config_yaml"], f"{cfg_path} (its config)")
    for name in SYSTEM_SECTIONS:
        try:
            section(cfg, name)
        except ConfigError as exc:
            raise UserError(f"{cfg_path}: section '{name}' is missing or malformed ({str(exc)[:200]})") from None
    if OmegaConf.select(cfg, "agent.name") == "po4ncpa":  # a received run's agent: its ranges, as at training
        try:
            check_rows(cfg, AGENT_CHECKS)
        except ConfigError as exc:
            raise UserError(f"{cfg_path}: {exc}") from None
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
        raise ConfigError(first_line(exc)) from None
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
    engine = evaluate_settings(cfg).engine
    if engine is not None and not ({"sim.engine", "sim"} & user_keys):
        cfg.sim.engine = engine  # an explicit sim.engine= wins
    validate(cfg, EXTRA_CHECKS)
    return cfg


def refuse_agent_overrides(run_cfg: DictConfig, overrides: Sequence[str]) -> None:
    """One-line :class:`ConfigError` for an ``agent=`` / ``agent.<key>=`` override of a run whose
    agent is trained: its settings are those recorded in its checkpoint, which an evaluation does
    not change (the override would be accepted and read by nothing)."""
    if str(OmegaConf.select(run_cfg, "agent.name")) in UNTRAINED:
        return
    for line in overrides:
        key = override_key(line)
        if key == "agent" or key.startswith(("agent.", "agent/")):
            raise ConfigError(f"{line}: the run's agent is trained and evaluated with the settings recorded in its "
                              "checkpoint, which an evaluation does not change; train (or fine-tune with init=<run>) "
                              "with it instead")


def run_target(cfg: DictConfig) -> str:
    """The ``run=`` of a composed ``evaluate`` config, ``latest`` resolved to the newest train run."""
    return resolve_latest(OmegaConf.select(cfg, "run", throw_on_missing=False), "checkpoints/latest.pt", "train run")


def evaluation_job(run_dir, overrides: Sequence[str] = (), composed: Optional[DictConfig] = None
                   ) -> tuple[DictConfig, DictConfig, Path, bool]:
    """What ``po4ncpa evaluate run=<run_dir> <overrides>`` will use: ``(config, run config, run
    directory, no run)``, the config being the run's own system and agent (the run config) with
    the evaluation's keys and the overrides (``run=none``: the composed system; the run directory
    is then where its evaluations go). ``composed``: the composed ``evaluate`` config, if the
    caller has it."""
    no_run = is_no_run(run_dir)
    if composed is None:
        composed = compose("evaluate", [o for o in overrides if not o.startswith("run=")]
                           + [f"run={NO_RUN if no_run else run_dir}"])
    if no_run:
        # No trained run: the system is the composed one, and the agent is evaluated only if it
        # needs no training (agent=phase_diversity, a baseline).
        run_cfg = OmegaConf.create({k: v for k, v in OmegaConf.to_container(composed, resolve=True).items()
                                    if k not in EVAL_KEYS})
        cfg = evaluation_config(run_cfg, composed, overrides)
        cfg.run = None
        return cfg, run_cfg, Path("outputs") / "evaluate" / f"{cfg.coronagraph.type}_{cfg.ncpa.mode}", True
    run_cfg = load_run_config(run_dir)
    refuse_agent_overrides(run_cfg, overrides)
    cfg = evaluation_config(run_cfg, composed, overrides)
    cfg.run = str(Path(str(run_dir)).resolve())  # the run itself, not `latest` (which may later name another run)
    return cfg, run_cfg, Path(str(run_dir)), False


def evaluate_run(run_dir, overrides: Sequence[str] = (), composed: Optional[DictConfig] = None,
                 log=print) -> tuple[Path, dict[str, Any]]:
    """``po4ncpa evaluate run=<run_dir> <overrides>`` from Python: ``(eval_dir, summary)``.

    ``composed``: the composed ``evaluate`` config when the caller has it (the CLI); otherwise it
    is composed here from ``overrides`` exactly as the CLI does. Writes the report unless
    ``evaluate.report=false``. An interrupt (Ctrl-C, SIGTERM) keeps the finished batches for a
    resume; an eval directory still empty is removed.
    """
    cfg, run_cfg, run_dir, no_run = evaluation_job(run_dir, overrides, composed)
    check_memory(cfg, len(controller_labels(cfg)) * batch_episodes(cfg, Protocol.from_config(cfg)),
                 "evaluate.batch_episodes (times the controllers)")
    out_dir = evaluate_settings(cfg).out_dir
    if out_dir is not None:
        eval_dir = Path(str(out_dir)).expanduser().resolve()  # a link the user names is its choice
    else:
        eval_dir = new_eval_dir(run_dir if no_run else run_dir / "eval")
    try:
        eval_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"evaluate.out_dir={eval_dir}: cannot create it ({exc.strerror})") from None
    lock = flock_dir(eval_dir, "eval.lock", "po4ncpa evaluate")
    try:
        try:
            with terminate_as_interrupt():
                summary = evaluate(cfg, run_cfg, run_dir, eval_dir, overrides=overrides, log=log)
        finally:
            (eval_dir / "eval.lock").unlink(missing_ok=True)
            lock.close()
    except BaseException as exc:
        # <run>/eval/<time>, then <run>/eval, if left empty (never a folder of the user's own)
        for d in (eval_dir,) if out_dir is not None or no_run else (eval_dir, eval_dir.parent):
            if d.is_dir() and not any(d.iterdir()):
                d.rmdir()
        if isinstance(exc, KeyboardInterrupt) and eval_dir.is_dir():
            raise Interrupted(eval_dir) from None
        raise
    if evaluate_settings(cfg).report:
        try:
            write_report(eval_dir)
        except KeyboardInterrupt:
            raise Interrupted(eval_dir, finished=True) from None
    return eval_dir, summary


class Interrupted(KeyboardInterrupt):
    """An evaluation stopped by Ctrl-C or SIGTERM; ``eval_dir`` holds its finished batches, or
    (``finished``) the whole evaluation, stopped while its report was drawn."""

    def __init__(self, eval_dir: Path, finished: bool = False):
        super().__init__(str(eval_dir))
        self.eval_dir, self.finished = eval_dir, finished
