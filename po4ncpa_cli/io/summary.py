"""``summary.json`` of an evaluation: its schema name and version, and the layout a reader relies on.

:func:`po4ncpa_cli.evaluation.build_summary` writes it (docs/files.md documents every key);
:func:`read_summary` reads it back for the report and refuses, in one line naming the first
problem, a file that is not JSON, not UTF-8, larger than :data:`MAX_BYTES` or nested deeper than
:data:`MAX_DEPTH`, or lacks a key of :data:`LAYOUT` or has a value of the wrong type or length
there, a number there that is not finite, a coronagraph or NCPA mode po4ncpa does not know, or a
controller name that is not a :data:`~po4ncpa_cli.io.names.SAFE_NAME` (it names files).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Optional

from ..config.checks import CORONAGRAPHS, NCPA_MODES
from ..errors import UserError, first_line
from .files import open_regular
from .names import name_problem

SCHEMA = "po4ncpa-eval-summary"
SCHEMA_VERSION = 1
#: A summary is a few hundred kB at most (54 modes, a few controllers): larger is not one.
MAX_BYTES = 64 * 2 ** 20
#: Nesting of mappings and lists a summary's reader accepts (the layout's is 5).
MAX_DEPTH = 32

#: A number (int or float, not a bool); a list of numbers; ``"*"``: every entry of a mapping.
NUMBER = "number"
NUMBERS = [NUMBER]
#: A string or null (``run`` of an evaluation without a trained run, ``run=none``).
OPTIONAL_STR = "optional str"
#: A finite number or null (a step response that never settles, a rejection that never crosses 1).
OPTIONAL_NUMBER = "optional number"
CONTRAST = {"separation_lambda_d": NUMBERS, "raw_contrast": NUMBERS}
CONTROLLER = {"strehl_percent": NUMBER, "strehl_median_percent": NUMBER, "median_rmse_nm": NUMBER,
              "modal_rms_nm": NUMBERS, "modal_mean_nm": NUMBERS, "modal_std_nm": NUMBERS,
              "contrast": CONTRAST, "contrast_noisy": CONTRAST}
#: What the report reads: key -> type, nested mappings, ``[type]`` for lists.
LAYOUT: dict[str, Any] = {
    "schema": str, "schema_version": int, "run": OPTIONAL_STR, "agent": str, "coronagraph": str, "ncpa_mode": str,
    "wall_time_s": NUMBER,
    "protocol": {"episodes": int, "steps": int, "discard": int, "seed": int, "first_episode": int},
    "noll_indices": [int], "radial_orders": [int],
    "reference": {"offaxis_peak_photons": NUMBER, "contrast_no_aberration": CONTRAST},
    "files": {"*": str},
    "controllers": {"*": CONTROLLER},
    "config": {"sim": {"engine": str}, "telescope": {"name": str, "pupil_pixels": int}, "dm": {"n_modes": int},
               "camera": {"noise": bool, "field_lambda_d": NUMBER}, "ncpa": {"r0_m": NUMBER, "L0_m": NUMBER}},
}


def _type_problem(value: Any, kind: Any, where: str) -> Optional[str]:
    if isinstance(kind, dict):
        if not isinstance(value, dict):
            return f"{where} is not a mapping"
        if "*" in kind:
            if not value:
                return f"{where} is empty"
            items = [(k, kind["*"]) for k in value]
        else:
            items = list(kind.items())
        for key, sub in items:
            if key not in value:
                return f"{where}.{key} is missing"
            problem = _type_problem(value[key], sub, f"{where}.{key}")
            if problem:
                return problem
        return None
    if isinstance(kind, list):
        if not isinstance(value, list):
            return f"{where} is not a list"
        return next((p for i, v in enumerate(value) if (p := _type_problem(v, kind[0], f"{where}[{i}]"))), None)
    if kind == NUMBER:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        name = "a finite number"
    elif kind == OPTIONAL_STR:
        ok, name = value is None or isinstance(value, str), "a string or null"
    elif kind == OPTIONAL_NUMBER:
        return None if value is None else _type_problem(value, NUMBER, where)
    else:
        ok, name = isinstance(value, kind) and (kind is bool or not isinstance(value, bool)), kind.__name__
    return None if ok else f"{where} is {value!r:.40}, expected {name}"


def summary_problem(summary: Any) -> Optional[str]:
    """The first way ``summary`` departs from :data:`LAYOUT` (or is inconsistent: lengths of the
    per-mode lists, a file and a noisy contrast for every controller), ``None`` if it does not."""
    problem = _type_problem(summary, LAYOUT, "summary")
    if problem:
        return problem.removeprefix("summary.")
    if summary["schema"] != SCHEMA or summary["schema_version"] != SCHEMA_VERSION:
        return f"schema {summary['schema']!r} version {summary['schema_version']!r}, expected {SCHEMA!r} {SCHEMA_VERSION}"
    if summary["coronagraph"] not in CORONAGRAPHS:
        return f"coronagraph is {summary['coronagraph']!r:.40}, expected one of {', '.join(CORONAGRAPHS)}"
    if summary["ncpa_mode"] not in NCPA_MODES:
        return f"ncpa_mode is {summary['ncpa_mode']!r:.40}, expected one of {', '.join(NCPA_MODES)}"
    order = summary.get("controller_order", list(summary["controllers"]))
    if not isinstance(order, list) or sorted(map(str, order)) != sorted(summary["controllers"]):
        return "controller_order does not list the controllers"
    for name in [summary["agent"], *summary["controllers"]]:
        problem = name_problem(name)
        if problem:
            return f"controller {problem}"
    n_modes = len(summary["noll_indices"])
    if len(summary["radial_orders"]) != n_modes:
        return f"radial_orders has {len(summary['radial_orders'])} entries, noll_indices {n_modes}"
    for name, c in summary["controllers"].items():
        if name not in summary["files"]:
            return f"files.{name} is missing"
        file = summary["files"][name]
        if not isinstance(file, str) or not file or Path(file).name != file or file in (".", ".."):  # read from the evaluation's own directory only
            return f"files.{name} is {file!r}, not a file name of the evaluation directory"
        for key in ("modal_rms_nm", "modal_mean_nm", "modal_std_nm"):
            if len(c[key]) != n_modes:
                return f"controllers.{name}.{key} has {len(c[key])} entries, noll_indices {n_modes}"
        for key in ("contrast", "contrast_noisy"):
            if len(c[key]["separation_lambda_d"]) != len(c[key]["raw_contrast"]):
                return f"controllers.{name}.{key}: separation_lambda_d and raw_contrast differ in length"
    return None


def _depth(value: Any) -> int:
    """Nesting depth of mappings and lists (1 for a scalar), without recursion (counted to :data:`MAX_DEPTH` + 1)."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        v, d = stack.pop()
        deepest = max(deepest, d)
        if d <= MAX_DEPTH and isinstance(v, (dict, list)):
            stack.extend((x, d + 1) for x in (v.values() if isinstance(v, dict) else v))
    return deepest


def _read_json(path: Path, what: str) -> Any:
    """The JSON at ``path`` (a regular file of at most :data:`MAX_BYTES`, nested at most
    :data:`MAX_DEPTH`); one-line :class:`UserError` naming ``what`` otherwise."""
    noun = what.split()[-1]
    try:
        size = path.stat().st_size
        if size > MAX_BYTES:
            raise UserError(f"{path}: not a po4ncpa {what} ({size} bytes; one is at most {MAX_BYTES} bytes)")
        with open_regular(path) as fh:  # a FIFO is refused, not waited on
            data = json.loads(fh.read().decode("utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:  # ValueError: JSON's, and integers of 4300+ digits
        raise UserError(f"{path}: unreadable {noun} ({first_line(exc)})") from None
    except RecursionError:
        raise UserError(f"{path}: unreadable {noun} (nested deeper than Python's JSON reader goes)") from None
    if _depth(data) > MAX_DEPTH:
        raise UserError(f"{path}: not a valid po4ncpa {what} (nested deeper than {MAX_DEPTH})")
    return data


def read_summary(path: Path) -> dict[str, Any]:
    """``summary.json`` at ``path``, checked against :data:`LAYOUT`; one-line :class:`UserError` otherwise."""
    path = Path(path)
    summary = _read_json(path, "evaluation summary")
    problem = summary_problem(summary)
    if problem:
        raise UserError(f"{path}: not a valid po4ncpa evaluation summary ({problem})")
    return summary


#: ``analysis.json`` of ``po4ncpa analyze`` (:func:`po4ncpa_cli.report.markdown.write_analysis`):
#: what the report's table reads, per controller; :data:`ANALYSIS_OPTIONAL` where present.
ANALYSIS_LAYOUT: dict[str, Any] = {"controllers": {"*": {
    "step_gain_median": NUMBER, "step_gain_min": NUMBER, "step_gain_max": NUMBER, "step_sign_right": int,
    "step_cases": int, "step_settle_median": OPTIONAL_NUMBER, "step_never_settled": int}}}
ANALYSIS_OPTIONAL = {"crossing_hz": OPTIONAL_NUMBER, "fixed_offset_noll": [int]}
ANALYSIS_OPTIONAL_TOP = {"noll_indices": [int], "mean_error_nm": [NUMBER]}


def read_analysis(path: Path) -> dict[str, Any]:
    """``analysis.json`` at ``path``, checked against :data:`ANALYSIS_LAYOUT` (and its optional
    keys' types where present); one-line :class:`UserError` otherwise."""
    path = Path(path)
    analysis = _read_json(path, "analysis")
    problem = _type_problem(analysis, ANALYSIS_LAYOUT, "analysis")
    if not problem:
        checks = [(analysis[k], t, k) for k, t in ANALYSIS_OPTIONAL_TOP.items() if k in analysis]
        checks += [(a[k], t, f"controllers.{name}.{k}") for name, a in analysis["controllers"].items()
                   for k, t in ANALYSIS_OPTIONAL.items() if k in a]
        problem = next((p for v, t, w in checks if (p := _type_problem(v, t, w))), None)
    if problem:
        raise UserError(f"{path}: not a valid po4ncpa analysis ({problem.removeprefix('analysis.')})")
    return analysis


def primary_controller(summary: dict[str, Any]) -> str:
    """The controller an evaluation is about: its agent, or (an evaluation of ``run=none``, whose
    agent was not evaluated) its first controller in the evaluation's own order
    (``controller_order``; ``summary.json`` is written with sorted keys, so the mapping's first
    key is the alphabetical first: ``fitting`` where phase diversity was evaluated first)."""
    if summary["agent"] in summary["controllers"]:
        return summary["agent"]
    return summary.get("controller_order", list(summary["controllers"]))[0]
