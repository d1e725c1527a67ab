"""A command's memory, estimated from its config before anything is allocated.

:func:`check_memory` sums the largest arrays a command will hold (:func:`memory_terms`) and refuses,
with one :class:`ConfigError` line, a config that needs more than the machine has available
(``MemAvailable``, or the headroom of the process's cgroup when lower, e.g. a SLURM job's). The estimates are upper
bounds of measured peaks (``tests/test_budget.py`` checks one against a real process):

* building the optical system: ``OPTICS_BASE_MIB + OPTICS_MIB_PER_PIXEL2 * P^2`` for a pupil of
  ``P = telescope.pupil_pixels`` (peak RSS measured 2026-12-18, VVC, train defaults, one
  environment: 999 / 2236 / 4312 / 7089 MiB at P = 128 / 256 / 384 / 512; SVC at 256: 1788 MiB);
* one frame of ``B`` environments with ``K`` AO sub-frames: ``B K P^2`` screens and fields
  (24 bytes per pixel) plus ``K`` FFTs of ``(2 P)^2`` (measured: 2310 MiB above the build for
  B = 16, K = 400, P = 128; estimated 2822 MiB);
* frames kept in memory: the replay buffer, a training's episodes before they are written, an
  evaluation's batch and the episodes of one controller when they are merged (images of
  ``n_det^2`` pixels, 4 bytes each, three per frame: noisy, noiseless, PSF).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

from omegaconf import DictConfig, OmegaConf

from ..errors import ConfigError
from .sections import section

MIB = 2 ** 20
GIB = 2 ** 30
#: Interpreter, torch and HCIPy, and the system's arrays per pupil pixel squared (MiB; see above).
OPTICS_BASE_MIB, OPTICS_MIB_PER_PIXEL2 = 600.0, 0.026
#: Bytes per pupil pixel of one sub-frame of one environment (screen, field, intermediate arrays).
FRAME_BYTES_PER_PIXEL = 24
#: Bytes per detector pixel of one stored frame (noisy, noiseless image and PSF in float32).
STORED_BYTES_PER_PIXEL = 3 * 4


def _get(cfg: DictConfig, key: str, default=None):
    return OmegaConf.select(cfg, key, default=default)


def detector_pixels(cfg: DictConfig) -> int:
    """Pixels of one detector image: ``(2 round(field x sampling) + 1)^2``."""
    camera = section(cfg, "camera")
    return (2 * round(float(camera.field_lambda_d) * float(camera.pixels_per_lambda_d)) + 1) ** 2


def memory_terms(cfg: DictConfig, num_envs: int, envs_key: str, held: bool = True) -> list[tuple[str, float, str]]:
    """``(what, bytes, keys that set it)`` for the largest arrays of a command simulating
    ``num_envs`` environments at once (set by ``envs_key``) with ``cfg``; ``held``: with the frames a
    training or an evaluation keeps (sections absent from ``cfg`` are skipped). The system's
    sections must be there (:class:`ConfigError` otherwise)."""
    P = int(section(cfg, "telescope").pupil_pixels)
    steps = int(section(cfg, "sim").episode_steps)
    stored = detector_pixels(cfg) * STORED_BYTES_PER_PIXEL  # bytes per kept frame
    ao = section(cfg, "aberrations").ao
    K = int(ao.subframes) if float(ao.rms_nm) > 0 else 1
    terms = [("the optical system", (OPTICS_BASE_MIB + OPTICS_MIB_PER_PIXEL2 * P * P) * MIB, "telescope.pupil_pixels"),
             (f"one frame of {num_envs} environments x {K} AO sub-frames",
              num_envs * K * P * P * FRAME_BYTES_PER_PIXEL + K * (2 * P) ** 2 * 16,
              f"aberrations.ao.subframes, telescope.pupil_pixels, {envs_key}")]
    if not held:
        return terms
    capacity = _get(cfg, "agent.replay_capacity")
    if capacity is not None and _get(cfg, "train") is not None:
        terms.append(("the replay buffer", int(capacity) * steps * stored, "agent.replay_capacity, sim.episode_steps"))
        per_file = int(_get(cfg, "train.episodes_per_file", 1))
        terms.append(("the episodes of one episode file", per_file * num_envs * steps * stored,
                      "train.episodes_per_file, train.num_envs, sim.episode_steps"))
    if _get(cfg, "evaluate") is not None and _get(cfg, "eval") is not None:
        mode = str(cfg.ncpa.mode)
        frames = int(_get(cfg, f"eval.{mode}.steps", steps))
        episodes = int(_get(cfg, f"eval.{mode}.episodes", 1))
        terms.append(("an evaluation batch", num_envs * frames * stored, f"{envs_key}, eval.{mode}.steps"))
        terms.append(("one controller's episodes", episodes * frames * stored, f"eval.{mode}.episodes, eval.{mode}.steps"))
    return terms


def _read_int(path: str) -> Optional[int]:
    try:
        text = Path(path).read_text().split()[0]
    except (OSError, IndexError):
        return None
    return int(text) if text.isdigit() else None


def available_bytes() -> Optional[int]:
    """Memory this process may still allocate: ``MemAvailable`` of ``/proc/meminfo``, lowered to
    a cgroup v2 limit's headroom when one is set; the physical memory where there is no
    ``/proc`` (macOS); None where neither is known (no check then)."""
    avail = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail = int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    if avail is None:
        try:
            avail = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            return None
    headroom = _cgroup_headroom()
    return avail if headroom is None else min(avail, headroom)


def _cgroup_headroom() -> Optional[int]:
    """Bytes this process's cgroup (v2, e.g. a SLURM job's or a container's) may still allocate:
    ``memory.max`` minus what it uses beside reclaimable page cache; None without a limit."""
    try:
        line = next(ln for ln in Path("/proc/self/cgroup").read_text().splitlines() if ln.startswith("0::"))
    except (OSError, StopIteration):
        return None
    group = Path("/sys/fs/cgroup") / line[3:].lstrip("/")
    limit, used = _read_int(str(group / "memory.max")), _read_int(str(group / "memory.current"))
    if limit is None or used is None:  # "max": no limit
        return None
    cache = 0
    try:
        for stat in (group / "memory.stat").read_text().splitlines():
            if stat.startswith("inactive_file "):
                cache = int(stat.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return max(limit - (used - cache), 0)


def check_memory(cfg: DictConfig, num_envs: int, envs_key: str, held: bool = True) -> None:
    """:class:`ConfigError` (one line: the estimate, what is available, the largest term and the
    keys that set it) when :func:`memory_terms` add up to more than :func:`available_bytes`."""
    avail = available_bytes()
    if avail is None:
        return
    terms = memory_terms(cfg, num_envs, envs_key, held)
    total = sum(b for _, b, _ in terms)
    if total <= avail:
        return
    what, size, keys = max(terms, key=lambda t: t[1])
    raise ConfigError(f"this command needs about {total / GIB:.1f} GiB of memory, more than the {avail / GIB:.1f} GiB "
                      f"available (largest: {what}, {size / GIB:.1f} GiB): reduce {keys}")
