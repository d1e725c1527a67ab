"""The evaluation's settings (``conf/eval/*.yaml``: ``eval``; ``conf/evaluate.yaml``: ``evaluate``)
as typed records, each with its range table (:mod:`po4ncpa_cli.config.records`).

:class:`EvalSettings` is the protocol (episodes and frames per mode, the frames left out, the
screens' seed and first episode), :class:`EvaluateSettings` how ``po4ncpa evaluate`` runs it
(controllers, checkpoint, engine, batch size, report, progress, output directory).
:data:`EVALUATION_CHECKS` is what ``po4ncpa evaluate`` checks beside the common rows.

Beside :mod:`po4ncpa_cli.evaluation`, not in :mod:`po4ncpa_cli.config`: ``evaluate.controllers``
is checked against the controllers that need no training (:data:`po4ncpa_cli.agents.UNTRAINED`),
which sit above ``config/``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from .agents import UNTRAINED
from .config.limits import MAX_BATCH, MAX_EPISODES, MAX_SEED, MAX_STEPS, is_int
from .config.records import Row, SettingsRecord
from .config.sections import ENGINES


@dataclass(frozen=True)
class ProtocolSettings(SettingsRecord):
    """``eval.static`` or ``eval.dynamic``: ``episodes`` episodes of ``steps`` frames, frames
    ``t < discard`` left out of every metric."""

    episodes: int
    steps: int
    discard: int


@dataclass(frozen=True)
class EvalSettings(SettingsRecord):
    """``eval``: the protocol of each NCPA mode; the ``seed`` of the screens and noise (None: the
    run's) and the index of the first episode (episode ``k`` is ``first_episode + k`` of that seed)."""

    static: ProtocolSettings
    dynamic: ProtocolSettings
    seed: Optional[int]
    first_episode: int

    RANGES = {
        "static.episodes": (lambda v, c: is_int(v) and 1 <= v <= MAX_EPISODES, f"an integer in [1, {MAX_EPISODES}]"),
        "dynamic.episodes": (lambda v, c: is_int(v) and 1 <= v <= MAX_EPISODES, f"an integer in [1, {MAX_EPISODES}]"),
        "static.steps": (lambda v, c: is_int(v) and 2 <= v <= MAX_STEPS, f"an integer in [2, {MAX_STEPS}]"),
        "dynamic.steps": (lambda v, c: is_int(v) and 2 <= v <= MAX_STEPS, f"an integer in [2, {MAX_STEPS}]"),
        "static.discard": (lambda v, c: is_int(v) and 0 <= v < c.eval.static.steps,
                           "an integer in [0, eval.static.steps)"),
        "dynamic.discard": (lambda v, c: is_int(v) and 0 <= v < c.eval.dynamic.steps,
                            "an integer in [0, eval.dynamic.steps)"),
        "seed": (lambda v, c: v is None or (is_int(v) and 0 <= v < MAX_SEED),
                 "null or a non-negative integer below 2**63"),
        "first_episode": (lambda v, c: is_int(v) and 0 <= v < MAX_SEED, "a non-negative integer below 2**63"),
    }


@dataclass(frozen=True)
class EvaluateSettings(SettingsRecord):
    """``evaluate``: the ``controllers`` in order (``agent``: the run's), the ``checkpoint``
    (best, latest or a path), the ``engine`` (None: the run's ``sim.engine``), episodes per
    controller simulated at once, whether to write the report, seconds between progress lines
    (0 or None: only per batch), and the output directory (None: ``<run>/eval/<time>/``)."""

    controllers: tuple[str, ...]
    checkpoint: str
    engine: Optional[str]
    batch_episodes: int
    report: bool
    progress_every_s: Optional[float]
    out_dir: Optional[str]

    RANGES = {
        "batch_episodes": (lambda v, c: is_int(v) and 1 <= v <= MAX_BATCH, f"an integer in [1, {MAX_BATCH}]"),
        "out_dir": (lambda v, c: v is None or (isinstance(v, (str, int)) and not isinstance(v, bool)
                                               and str(v).strip() != ""), "null or a directory path"),
        "engine": (lambda v, c: v is None or v in ENGINES, f"null or one of {', '.join(ENGINES)}"),
        "controllers": (lambda v, c: len(v) >= 1 and len(set(v)) == len(v)
                        and all(x in ("agent", *UNTRAINED) for x in v),
                        f"a non-empty list of distinct names from: agent, {', '.join(UNTRAINED)}"),
    }


#: The range rows ``po4ncpa evaluate`` adds to the common ones: the protocol's and the command's.
EVALUATION_CHECKS: list[Row] = EvalSettings.checks("eval") + EvaluateSettings.checks("evaluate")
