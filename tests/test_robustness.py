"""Hostile and broken input (issue 6): every case gives one line, a non-zero exit, no traceback,
keeps every earlier file intact and never executes code from a data file.

``CASES`` is the single list behind both the tests and the table of ``docs/bad-inputs.md``:
``test_docs_table_matches_cases`` fails when they differ. Regenerate the table with

    .venv/bin/python -m tests.test_robustness > /dev/null   # rewrites docs/bad-inputs.md

Each case runs the real console script in-process (``po4ncpa_cli.cli.main``, much faster than a
subprocess; ``test_cli.py`` covers the subprocess path) from a temporary working directory, or
calls a library function (``kind="api"``). ``sees`` is the exact line the user sees, with
``{tmp}`` for the temporary directory and ``...`` for text that varies (library messages).
"""

from __future__ import annotations

import errno
import json
import os
import pickle
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

import h5py
import numpy as np
import pytest

from tests.conftest import evaluated_template, tiny_training

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "bad-inputs.md"
TINY = ["telescope=tiny", "dm.n_modes=5", "camera.noise=false"]
#: A po4ncpa training of about a second an episode (as in test_resume.py).
SMALL = tiny_training(False, "train.checkpoint_every=1", "train.episodes_per_file=1", "train.progress=none")


@dataclass
class Case:
    """One bad input. ``args``: the po4ncpa command line (``{tmp}`` substituted), or for
    ``kind="api"`` the call shown in the table. ``setup(tmp)`` prepares files; ``inject(mp, tmp)``
    patches faults in (monkeypatch); ``check(tmp)`` asserts afterwards (earlier files intact, no
    code ran). ``call(tmp)`` is the library call of an ``api`` case."""

    id: str
    what: str
    args: list[str]
    sees: str
    exit: int | str = 2
    kind: str = "cli"
    setup: Optional[Callable[[Path], None]] = None
    inject: Optional[Callable] = None
    check: Optional[Callable[[Path], None]] = None
    call: Optional[Callable[[Path], None]] = None
    marks: list = field(default_factory=list)
    shown: Optional[str] = None  # the command as the table shows it (default: args)


# --------------------------------------------------------------------------------------------
# Files the cases need
# --------------------------------------------------------------------------------------------
def episode(k: int = 0, steps: int = 3, n_modes: int = 5) -> dict:
    rng = np.random.default_rng(k)
    return {"episode": k, "controller": "open_loop", "seed": 0,
            "images": rng.random((steps, 33, 33), dtype=np.float32), "dm_coeffs": np.zeros((steps, n_modes)),
            "ncpa_coeffs": rng.normal(size=(steps, n_modes)) * 1e-7, "strehl": np.full(steps, 0.9),
            "reward": -rng.random(steps)}


def write_good_h5(path: Path, k: int = 0) -> Path:
    from po4ncpa_cli.io.storage import write_episodes

    return write_episodes(path, [episode(k)], {"config_yaml": "seed: 0\n", "seed": 0})


def truncated_h5(tmp: Path) -> None:
    data = write_good_h5(tmp / "good.h5").read_bytes()
    (tmp / "bad.h5").write_bytes(data[: len(data) // 2])


def random_bytes_h5(tmp: Path) -> None:
    (tmp / "bad.h5").write_bytes(np.random.default_rng(0).bytes(4096))


def empty_h5(tmp: Path) -> None:
    (tmp / "bad.h5").write_bytes(b"")


def foreign_h5(tmp: Path) -> None:
    with h5py.File(tmp / "bad.h5", "w") as f:
        f.create_dataset("data", data=np.arange(10))


def episodes_not_a_group_h5(tmp: Path) -> None:
    write_good_h5(tmp / "bad.h5")
    with h5py.File(tmp / "bad.h5", "r+") as f:
        del f["episodes"]
        f.create_dataset("episodes", data=np.arange(3))


def missing_dataset_h5(tmp: Path) -> None:
    write_good_h5(tmp / "bad.h5")
    with h5py.File(tmp / "bad.h5", "r+") as f:
        del f["episodes/000000/strehl"]


def ragged_h5(tmp: Path) -> None:
    write_good_h5(tmp / "bad.h5")
    with h5py.File(tmp / "bad.h5", "r+") as f:
        del f["episodes/000000/reward"]
        f["episodes/000000"].create_dataset("reward", data=np.zeros(7))


def future_version_h5(tmp: Path) -> None:
    write_good_h5(tmp / "bad.h5")
    with h5py.File(tmp / "bad.h5", "r+") as f:
        f.attrs["schema_version"] = 99


class Canary:
    """Pickles to ``open(<canary>, "w")``: unpickling it creates the canary file."""

    def __init__(self, path: Path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def canary(tmp: Path) -> Path:
    return tmp / "CODE_WAS_EXECUTED"


def pickled_code_file(tmp: Path) -> None:
    (tmp / "config.pickle").write_bytes(pickle.dumps(Canary(canary(tmp))))


def pickled_code_h5(tmp: Path) -> None:
    """A po4ncpa episode file whose attribute and an opaque dataset hold a live pickle."""
    write_good_h5(tmp / "bad.h5")
    payload = pickle.dumps(Canary(canary(tmp)))
    with h5py.File(tmp / "bad.h5", "r+") as f:
        f.attrs["config_yaml"] = np.void(payload)
        f["episodes/000000"].create_dataset("extra", data=np.void(payload))


def no_canary(tmp: Path) -> None:
    assert not canary(tmp).exists(), "code from a data file was executed"


def read_bad_h5(tmp: Path) -> None:
    from po4ncpa_cli.io.storage import read_episodes

    read_episodes(tmp / "bad.h5")


def checkpoint_payload(**agent) -> dict:
    from po4ncpa_cli.io.checkpoint import FORMAT, VERSION

    return {"format": FORMAT, "version": VERSION, "kind": "latest", "config_yaml": "seed: 0\n", "packages": "{}",
            "agent": agent, "trainer": {}, "rng": {}}


def write_checkpoint(tmp: Path, payload) -> Path:
    import torch

    path = tmp / "run" / "checkpoints" / "latest.pt"
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(payload, path)
    return path


def pickled_code_checkpoint(tmp: Path) -> None:
    import torch

    write_checkpoint(tmp, checkpoint_payload(weights=torch.zeros(3), hook=Canary(canary(tmp))))


def raw_pickle_checkpoint(tmp: Path) -> None:
    path = write_checkpoint(tmp, checkpoint_payload())
    path.write_bytes(pickle.dumps(Canary(canary(tmp))))


def truncated_checkpoint(tmp: Path) -> None:
    import torch

    path = write_checkpoint(tmp, checkpoint_payload(weights=torch.arange(10000.0)))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def garbage_checkpoint(tmp: Path) -> None:
    path = write_checkpoint(tmp, checkpoint_payload())
    path.write_bytes(np.random.default_rng(1).bytes(2048))


def foreign_checkpoint(tmp: Path) -> None:
    import torch

    write_checkpoint(tmp, {"state_dict": {"w": torch.zeros(2)}})


def load_bad_checkpoint(tmp: Path) -> None:
    from po4ncpa_cli.io.checkpoint import load_checkpoint

    load_checkpoint(tmp / "run" / "checkpoints" / "latest.pt")


def train_run_dir(tmp: Path) -> Path:
    """A train run directory (``.hydra/config.yaml`` of a tiny config) without checkpoints."""
    from po4ncpa_cli.config import compose, to_yaml

    run = tmp / "run"
    (run / ".hydra").mkdir(parents=True, exist_ok=True)
    (run / ".hydra" / "config.yaml").write_text(to_yaml(compose("train", TINY)))
    (run / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in TINY))
    return run


def yaml_code_run(tmp: Path) -> None:
    run = train_run_dir(tmp)
    (run / ".hydra" / "config.yaml").write_text(f"seed: !!python/object/apply:builtins.open ['{canary(tmp)}', 'w']\n")


def run_with(checkpoint_setup: Callable[[Path], None], name: str = "best.pt") -> Callable[[Path], None]:
    """A train run directory whose ``checkpoints/<name>`` is made by ``checkpoint_setup``."""

    def setup(tmp: Path) -> None:
        train_run_dir(tmp)
        checkpoint_setup(tmp)
        latest = tmp / "run" / "checkpoints" / "latest.pt"
        if name != "latest.pt":
            latest.rename(latest.with_name(name))

    return setup


def checkpoint_of(*overrides: str) -> Callable[[Path], None]:
    """A checkpoint (valid agent config, no networks) of a run trained with ``TINY + overrides``."""

    def setup(tmp: Path) -> None:
        from po4ncpa_cli.config import compose, to_yaml

        cfg = compose("train", [*TINY, *overrides])
        payload = checkpoint_payload(agent_config_yaml=to_yaml(cfg.agent))
        payload["config_yaml"] = to_yaml(cfg)
        write_checkpoint(tmp, payload)

    return setup


def edited_run_config(*overrides: str) -> Callable[[Path], None]:
    """A run trained with ``TINY`` (checkpoint) whose ``.hydra/config.yaml`` now says ``TINY + overrides``."""

    def setup(tmp: Path) -> None:
        from po4ncpa_cli.config import compose, to_yaml

        run_with(checkpoint_of())(tmp)
        (tmp / "run" / ".hydra" / "config.yaml").write_text(to_yaml(compose("train", [*TINY, *overrides])))

    return setup


def run_config_with(edit: Callable[[dict], None]) -> Callable[[Path], None]:
    """A run whose ``.hydra/config.yaml`` (of ``TINY``) is changed by ``edit(dict)``."""

    def setup(tmp: Path) -> None:
        import yaml

        run_with(checkpoint_of())(tmp)
        path = tmp / "run" / ".hydra" / "config.yaml"
        cfg = yaml.safe_load(path.read_text())
        edit(cfg)
        path.write_text(yaml.safe_dump(cfg))

    return setup


def resumable_run(tmp: Path) -> None:
    """A run directory of a tiny config with a checkpoint (no networks: it is refused later)."""
    from po4ncpa_cli.config import compose, to_yaml

    train_run_dir(tmp)
    payload = checkpoint_payload()
    payload["config_yaml"] = to_yaml(compose("train", TINY))
    write_checkpoint(tmp, payload)


def resumable_run_at(name: str) -> Callable[[Path], None]:
    """:func:`resumable_run`, moved to ``tmp / name`` (a multirun job's name, non-ASCII letters)."""

    def setup(tmp: Path) -> None:
        resumable_run(tmp)
        (tmp / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp / "run").rename(tmp / name)

    return setup


def evaluated_run(tmp: Path) -> Path:
    """A copy of :func:`tests.conftest.evaluated_template` at ``tmp/run``; its eval directory."""
    shutil.copytree(evaluated_template(), tmp / "run")
    (eval_dir,) = (tmp / "run" / "eval").iterdir()
    return eval_dir


def evaluation_with(make_bad: Callable[[Path], None]) -> Callable[[Path], None]:
    """An evaluated run whose episode files are replaced by ``make_bad(tmp)``'s ``bad.h5``."""

    def setup(tmp: Path) -> None:
        eval_dir = evaluated_run(tmp)
        make_bad(tmp)
        for f in eval_dir.glob("episodes_*.h5"):
            shutil.copyfile(tmp / "bad.h5", f)

    return setup


def summary_edited(edit: Callable[[dict], Any]) -> Callable[[Path], None]:
    """An evaluated run whose ``summary.json`` is changed by ``edit(summary)`` (in place)."""

    def setup(tmp: Path) -> None:
        path = evaluated_run(tmp) / "summary.json"
        summary = json.loads(path.read_text())
        edit(summary)
        path.write_text(json.dumps(summary))

    return setup


def evaluation_file(path: str, data: bytes) -> Callable[[Path], None]:
    """An evaluated run with ``data`` written to ``path`` (relative to the eval directory)."""

    def setup(tmp: Path) -> None:
        (evaluated_run(tmp) / path).write_bytes(data)

    return setup


def empty_image_in_episode_files(tmp: Path) -> None:
    """An evaluated run whose episode files hold an empty ``mean_image_noiseless`` in every episode."""
    eval_dir = evaluated_run(tmp)
    for path in eval_dir.glob("episodes_*.h5"):
        with h5py.File(path, "r+") as f:
            for group in f["episodes"].values():
                del group["mean_image_noiseless"]
                group["mean_image_noiseless"] = np.zeros((0,))


def deleted_cwd(tmp: Path) -> None:
    (tmp / "gone").mkdir()
    os.chdir(tmp / "gone")
    (tmp / "gone").rmdir()


def no_sweep_dir(tmp: Path) -> None:
    assert not (tmp / "sweep").exists(), "a refused sweep started a job"


def run_record_intact(tmp: Path) -> None:
    """The run's ``.hydra/`` record is as :func:`resumable_run` wrote it (Hydra did not overwrite it)."""
    from po4ncpa_cli.config import compose, to_yaml

    hydra_dir = tmp / "run" / ".hydra"
    assert (hydra_dir / "config.yaml").read_text() == to_yaml(compose("train", TINY))
    assert (hydra_dir / "overrides.yaml").read_text() == "".join(f"- {o}\n" for o in TINY)


def corrupt_overrides(tmp: Path) -> None:
    resumable_run(tmp)
    (tmp / "run" / ".hydra" / "overrides.yaml").write_text("- [unclosed\n")


_HELD_LOCKS: list = []


def run_dir_in_use(tmp: Path) -> None:
    """Another po4ncpa train holds the run directory's lock (here: this process, on another fd)."""
    from po4ncpa_cli.io.resume import lock_run_dir

    (tmp / "run").mkdir()
    _HELD_LOCKS.append(lock_run_dir(tmp / "run"))


VICTIM = b"a file of the user's own, outside the run\n"


def _absent(path: Path) -> None:
    """A rejected command made no directory at ``path``."""
    assert not path.exists(), sorted(path.rglob("*"))


def victim_intact(tmp: Path) -> None:
    """The file outside the run is byte-identical and still a file."""
    assert (tmp / "victim.txt").read_bytes() == VICTIM


def symlinked_lock(name: str) -> Callable[[Path], None]:
    """``tmp/run/<name>`` is a symbolic link to a file of the user's own, ``tmp/victim.txt``."""

    def setup(tmp: Path) -> None:
        (tmp / "victim.txt").write_bytes(VICTIM)
        (tmp / "run").mkdir()
        (tmp / "run" / name).symlink_to(tmp / "victim.txt")

    return setup


def site_config(name: str, text: str) -> Callable[[Path], None]:
    """``tmp/conf/local/<name>.yaml`` holding ``text`` (the working directory's site configs), and the victim file."""

    def setup(tmp: Path) -> None:
        (tmp / "victim.txt").write_bytes(VICTIM)
        (tmp / "conf" / "local").mkdir(parents=True)
        (tmp / "conf" / "local" / f"{name}.yaml").write_text(text.replace("{tmp}", str(tmp)))

    return setup


#: A site config whose Hydra callback would truncate the victim file (``open(victim, mode="w")``).
CALLBACK_SITE_CONFIG = """# @package _global_
hydra:
  callbacks:
    grab: {_target_: builtins.open, file: "{tmp}/victim.txt", mode: w}
"""

#: A Hydra callback of the right class whose arguments hold a callable (Hydra instantiates recursively).
NESTED_TARGET_SITE_CONFIG = """# @package _global_
hydra:
  callbacks:
    log:
      _target_: hydra.experimental.callbacks.LogJobReturnCallback
      grab: {_target_: builtins.open, file: "{tmp}/victim.txt", mode: w}
"""

#: A "billion laughs": nine lines of YAML aliases that expand to 9**9 strings.
ALIAS_BOMB = "".join(f"{c}: &{c} [{', '.join([f'*{p}'] * 9) if p else ', '.join(['lol'] * 9)}]\n"
                     for p, c in zip([""] + list("abcdefgh"), "abcdefghi"))


def site_default_not_applied(tmp: Path) -> None:
    """The victim is intact and the run's recorded config has the package's seed, not the site default's 7."""
    import yaml

    victim_intact(tmp)
    (recorded,) = tmp.glob("outputs/inspect/*/*/.hydra/config.yaml")
    assert yaml.safe_load(recorded.read_text())["seed"] == 0


def run_config_bomb(tmp: Path) -> None:
    """A run whose ``.hydra/config.yaml`` ends with :data:`ALIAS_BOMB`."""
    run_with(checkpoint_of())(tmp)
    path = tmp / "run" / ".hydra" / "config.yaml"
    path.write_text(path.read_text() + ALIAS_BOMB)


# ---- round four: folders and files someone else wrote
#: A folder of someone else's, named like a run's contents (relative path -> bytes).
THEIRS = {"notes.txt": b"their notes\n", "data.tmp-123": b"their temporary file\n",
          "episodes/train_000000-000001.h5": b"their episodes\n", "checkpoints/best.pt": b"their checkpoint\n",
          "train_log.csv": b"their,log\n1,2\n", ".hydra/config.yaml": b"their: config\n",
          "partial/batch_00000_open_loop.h5": b"their batch\n"}


def _snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _record_theirs(tmp: Path) -> None:
    """Keep what ``tmp/theirs`` holds now (outside it), for :func:`their_folder_intact`."""
    (tmp / "theirs.pickle").write_bytes(pickle.dumps(_snapshot(tmp / "theirs")))


def their_folder(tmp: Path) -> None:
    """``tmp/theirs``: :data:`THEIRS`, files po4ncpa did not write."""
    for rel, data in THEIRS.items():
        (tmp / "theirs" / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp / "theirs" / rel).write_bytes(data)
    _record_theirs(tmp)


def their_folder_intact(tmp: Path) -> None:
    """Every file of ``tmp/theirs`` byte-identical to what the setup left, and nothing added there."""
    assert _snapshot(tmp / "theirs") == pickle.loads((tmp / "theirs.pickle").read_bytes())


def their_summary(tmp: Path) -> None:
    """:func:`their_folder` with a ``summary.json`` of theirs too (a finished evaluation, not po4ncpa's)."""
    their_folder(tmp)
    (tmp / "theirs" / "summary.json").write_bytes(b"{}\n")
    _record_theirs(tmp)


def resumable_run_linking(folder: str) -> Callable[[Path], None]:
    """:func:`resumable_run` whose ``folder`` (``episodes``, ``.hydra``) is a symbolic link to
    ``tmp/theirs`` (:func:`their_folder`; for ``.hydra``, the run's records moved there)."""

    def setup(tmp: Path) -> None:
        resumable_run(tmp)
        their_folder(tmp)
        link = tmp / "run" / folder
        if link.exists():
            for p in link.iterdir():
                shutil.move(str(p), str(tmp / "theirs" / p.name))
            link.rmdir()
        link.symlink_to(tmp / "theirs", target_is_directory=True)
        _record_theirs(tmp)

    return setup


def no_pwn_dir(tmp: Path) -> None:
    """No directory was made from a controller's name."""
    assert not any(p.name == "pwn" for p in tmp.rglob("*")), sorted(tmp.rglob("*pwn*"))


# ---- helpers for tests/test_robustness.py (issue 34, item 4: every page escapes what it shows) -----
#: Raw HTML, an event handler, a remote image, a javascript: link, a backtick and a | in one value.
HOSTILE_TEXT = ("<script>alert(1)</script><img src=x onerror=alert(2)> ![p](https://evil.example/p.png) "
                "[l](javascript:alert(3)) `tick` a | b")


def hostile_texts(s: dict) -> None:
    """summary.json edit: the run, the checkpoint and the telescope's name carry :data:`HOSTILE_TEXT`."""
    s["run"] = f"{s['run']}/{HOSTILE_TEXT}"
    s["checkpoint"] = HOSTILE_TEXT
    s["config"]["telescope"]["name"] = HOSTILE_TEXT


def _eval_dir(tmp: Path) -> Path:
    (eval_dir,) = (tmp / "run" / "eval").iterdir()
    return eval_dir


def pages_inert(tmp: Path) -> None:
    """report.md (rendered as CommonMark + GFM tables) and report.html run nothing and load nothing."""
    from tests.test_pages_escape import _md_html, assert_inert

    eval_dir = _eval_dir(tmp)
    assert_inert(_md_html((eval_dir / "report.md").read_text()), "report.md")
    assert_inert((eval_dir / "report.html").read_text(), "report.html")


def analysis_breaker(tmp: Path) -> None:
    """An evaluated run whose analysis.json names a controller with a `|`, backticks and an <img onerror>."""
    from tests.test_pages_escape import BREAKER

    row = {"step_gain_median": 1.0, "step_gain_min": 0.9, "step_gain_max": 1.1, "step_sign_right": 5,
           "step_cases": 5, "step_settle_median": 2, "step_never_settled": 0, "fixed_offset_noll": []}
    (evaluated_run(tmp) / "analysis.json").write_text(json.dumps({"controllers": {BREAKER: row}}))


def tables_whole(tmp: Path) -> None:
    """Every table row of report.md keeps its header's cell count; the controller's name is one cell."""
    import html as html_module

    from tests.test_pages_escape import BREAKER, _Html, _md_html

    rendered = _md_html((_eval_dir(tmp) / "report.md").read_text())
    rows = _Html(rendered).rows
    assert rows[-2:] == [7, 7] and all(n == 8 for n in rows[:-2]), rows  # comparison: 8 cells; analysis: 7
    cells = [html_module.unescape(re.sub(r"<[^>]+>", "", c)) for c in re.findall(r"<td[^>]*>(.*?)</td>", rendered)]
    assert BREAKER in cells


def run_in_folder(name: str) -> Callable[[Path], None]:
    """A directory of runs ``{tmp}/runs`` holding one evaluated run at ``runs/<name>/run``."""

    def setup(tmp: Path) -> None:
        evaluated_run(tmp)
        (tmp / "runs" / name).mkdir(parents=True)
        (tmp / "run").rename(tmp / "runs" / name / "run")

    return setup


def index_links_relative(tmp: Path) -> None:
    """index.html and index.md link each report by a relative path below {tmp}/runs that resolves."""
    from urllib.parse import unquote

    from tests.test_pages_escape import _Html, _md_html, assert_inert

    root = tmp / "runs"
    for page in ((root / "index.html").read_text(), _md_html((root / "index.md").read_text())):
        assert_inert(page, "index")
        hrefs = [a["href"] for tag, a in _Html(page).tags if tag == "a"]
        assert hrefs and all((root / unquote(h)).is_file() for h in hrefs), hrefs
        assert not any(h.startswith("javascript:") for h in hrefs), hrefs


def csv_cells_quoted(tmp: Path) -> None:
    """No cell of index.csv starts like a formula; the numbers stay numbers."""
    import csv

    with open(tmp / "runs" / "index.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows and all(not c.startswith(("=", "+", "-", "@", "\t", "\r")) for r in rows for c in r.values())
    assert all(r["eval_dir"].startswith("'=1+2/run/eval/") for r in rows)
    assert all(float(r["strehl_percent"]) > 0 for r in rows)


def fits_verify(tmp: Path) -> None:
    """Every FITS file of the evaluation opens and passes astropy's verify('exception'); report.md is there."""
    from astropy.io import fits

    eval_dir = _eval_dir(tmp)
    assert (eval_dir / "report.md").is_file()
    paths = sorted((eval_dir / "fits").glob("*.fits"))
    assert paths
    for path in paths:
        with fits.open(path) as hdul:
            hdul.verify("exception")
            assert all(32 <= ord(c) < 127 for c in str(hdul[0].header["TELCONF"]))


def nan_in_episode_attrs(tmp: Path) -> None:
    """An evaluated run whose episode files record lambda/D as NaN (summary.json's numbers must be finite)."""
    for path in evaluated_run(tmp).glob("episodes_*.h5"):
        with h5py.File(path, "r+") as f:
            f.attrs["lambda_over_d_mas"] = float("nan")


def deep_tree(tmp: Path) -> None:
    """{tmp}/runs: one evaluated run and a chain of 1100 folders (mkdir(parents=True) and rmtree recurse)."""
    run_in_folder("shallow")(tmp)
    level = str(tmp / "runs")
    for _ in range(1100):
        level += "/a"
        os.mkdir(level)


def deep_tree_removed(tmp: Path) -> None:
    """Remove deep_tree's chain from the bottom up (pytest's cleanup would recurse); the run is intact."""
    levels = [str(tmp / "runs" / "a")]
    for _ in range(1099):
        levels.append(levels[-1] + "/a")
    for level in reversed(levels):
        os.rmdir(level)
    assert not (tmp / "runs" / "index.md").exists() and (tmp / "runs" / "shallow" / "run" / "eval").is_dir()


def evaluation_naming_another_run(tmp: Path) -> None:
    """An evaluation moved out of its run to ``tmp/moved``, whose summary.json names as its run
    ``tmp/elsewhere``: a run directory of someone else's holding a training log."""
    eval_dir = evaluated_run(tmp)
    shutil.move(str(eval_dir), str(tmp / "moved"))
    train_run_dir(tmp)
    (tmp / "run").rename(tmp / "elsewhere")
    (tmp / "elsewhere" / "train_log.csv").write_text("episode,frames,wall_time_s,strehl\n0,20,1.0,0.5\n1,40,2.0,0.6\n")
    path = tmp / "moved" / "summary.json"
    summary = json.loads(path.read_text())
    summary["run"] = str(tmp / "elsewhere")
    path.write_text(json.dumps(summary))


def no_training_curve_from_elsewhere(tmp: Path) -> None:
    """The report of ``tmp/moved`` is written, without a training curve (it would be the other folder's log)."""
    assert (tmp / "moved" / "report.md").is_file()
    assert not (tmp / "moved" / "training_curve.png").exists()

SECRET = b"SECRET-0123456789-do-not-read-" * 40


def secret_files(tmp: Path) -> None:
    """``tmp/secret.txt`` and ``tmp/secret.h5``: files of the user's that a received file must never reach."""
    (tmp / "secret.txt").write_bytes(SECRET)
    with h5py.File(tmp / "secret.h5", "w") as f:
        f["x"] = np.frombuffer(SECRET[:1200], dtype=np.float64)


def secret_intact(tmp: Path) -> None:
    assert (tmp / "secret.txt").read_bytes() == SECRET


def external_storage_h5(tmp: Path) -> None:
    """``bad.h5`` whose mean_psf keeps its data in ``tmp/secret.txt`` (HDF5 external raw storage)."""
    secret_files(tmp)
    write_good_h5(tmp / "bad.h5")
    with h5py.File(tmp / "bad.h5", "r+") as f:
        f["episodes/000000"].create_dataset("mean_psf", shape=(33, 33), dtype="u1",
                                            external=[(str(tmp / "secret.txt"), 0, 33 * 33)])


def external_link_h5(tmp: Path) -> None:
    """``bad.h5`` whose mean_psf is an external link to ``tmp/secret.h5``."""
    secret_files(tmp)
    write_good_h5(tmp / "bad.h5")
    with h5py.File(tmp / "bad.h5", "r+") as f:
        f["episodes/000000/mean_psf"] = h5py.ExternalLink(str(tmp / "secret.h5"), "/x")


def soft_link_h5(tmp: Path) -> None:
    write_good_h5(tmp / "bad.h5")
    with h5py.File(tmp / "bad.h5", "r+") as f:
        f["episodes/000000/mean_psf"] = h5py.SoftLink("/episodes/000000/strehl")


def virtual_h5(tmp: Path) -> None:
    """``bad.h5`` with a virtual dataset whose data are ``tmp/secret.h5``'s."""
    secret_files(tmp)
    write_good_h5(tmp / "bad.h5")
    with h5py.File(tmp / "bad.h5", "r+") as f:
        layout = h5py.VirtualLayout(shape=(150,), dtype="f8")
        layout[:] = h5py.VirtualSource(str(tmp / "secret.h5"), "x", shape=(150,))
        f["episodes/000000"].create_virtual_dataset("residual_rms", layout)


def gzip_bomb_h5(tmp: Path) -> None:
    """``bad.h5`` of 0.3 MB whose one episode's 60 zero frames of 1024 x 1024 inflate to 240 MiB."""
    write_good_h5(tmp / "bad.h5")
    with h5py.File(tmp / "bad.h5", "r+") as f:
        g = f["episodes/000000"]
        for name in list(g):
            del g[name]
        images = g.create_dataset("images", shape=(60, 1024, 1024), dtype="f4", chunks=(1, 1024, 1024),
                                  compression="gzip", compression_opts=9)
        for t in range(60):
            images[t] = np.zeros((1024, 1024), np.float32)
        for name in ("strehl", "reward"):
            g[name] = np.zeros(60)
        for name in ("dm_coeffs", "ncpa_coeffs"):
            g[name] = np.zeros((60, 5))


def declared_huge_h5(tmp: Path) -> None:
    write_good_h5(tmp / "bad.h5")
    with h5py.File(tmp / "bad.h5", "r+") as f:
        f["episodes/000000"].create_dataset("extra", shape=(100000, 100000), dtype="f8", chunks=(1000, 1000))


def float16_h5(tmp: Path) -> None:
    write_good_h5(tmp / "bad.h5")
    with h5py.File(tmp / "bad.h5", "r+") as f:
        del f["episodes/000000/strehl"]
        f["episodes/000000/strehl"] = np.full(3, 0.9, np.float16)


def off_layout_shape_h5(tmp: Path) -> None:
    write_good_h5(tmp / "bad.h5")
    with h5py.File(tmp / "bad.h5", "r+") as f:
        del f["episodes/000000/ncpa_coeffs"]
        f["episodes/000000/ncpa_coeffs"] = np.zeros((3, 100000))


def fifo_h5(tmp: Path) -> None:
    os.mkfifo(tmp / "bad.h5")


def fifo_episode_files(tmp: Path) -> None:
    for f in evaluated_run(tmp).glob("episodes_*.h5"):
        f.unlink()
        os.mkfifo(f)


def fifo_at(relative: str) -> Callable[[Path], None]:
    """An evaluated run whose ``relative`` path (from the eval directory) is a FIFO."""

    def setup(tmp: Path) -> None:
        path = evaluated_run(tmp) / relative
        path.unlink(missing_ok=True)
        os.mkfifo(path)

    return setup


def linked_fits_folder(tmp: Path) -> None:
    """An evaluated run whose ``fits/`` is a symbolic link to ``tmp/victim``, a folder of the user's."""
    eval_dir = evaluated_run(tmp)
    (tmp / "victim").mkdir()
    (tmp / "victim" / "open_loop_psf.fits").write_bytes(SECRET)
    shutil.rmtree(eval_dir / "fits", ignore_errors=True)
    (eval_dir / "fits").symlink_to(tmp / "victim", target_is_directory=True)


def victim_folder_intact(tmp: Path) -> None:
    assert os.listdir(tmp / "victim") == ["open_loop_psf.fits"]
    assert (tmp / "victim" / "open_loop_psf.fits").read_bytes() == SECRET

def evaluations_one_future_dated(tmp: Path) -> None:
    """Two evaluated runs under ``tmp/outputs``: ``b``'s evaluation (its summary.json) dated in the
    year 2100, as an archive made elsewhere can unpack it; ``a``'s made now."""
    for name in ("a", "b"):
        (tmp / "outputs" / name).mkdir(parents=True)
        shutil.move(str(evaluated_run(tmp).parent.parent), str(tmp / "outputs" / name / "run"))
    future = 4_102_444_800  # 2100-01-01
    for summary in (tmp / "outputs" / "b").rglob("summary.json"):
        os.utime(summary, (future, future))


def latest_is_not_the_future_one(tmp: Path) -> None:
    assert list((tmp / "outputs" / "a").rglob("report.md")) and not list((tmp / "outputs" / "b").rglob("report.md"))
    shutil.rmtree(tmp / "outputs")  # (the rejected-command check of other cases looks for it)

def outputs_with_a_loose_evaluation(tmp: Path) -> None:
    """``tmp/outputs``: a trained run's evaluation under ``train/`` and a ``run=none`` evaluation
    under ``evaluate/`` (outside any run's ``eval/``), as po4ncpa writes them."""
    eval_dir = evaluated_run(tmp)
    (tmp / "outputs" / "train").mkdir(parents=True)
    loose = tmp / "outputs" / "evaluate" / "svc_static" / "2026-12-22_10-00-00"
    loose.parent.mkdir(parents=True)
    shutil.copytree(eval_dir, loose)
    summary = json.loads((loose / "summary.json").read_text())
    summary["run"] = None
    (loose / "summary.json").write_text(json.dumps(summary))
    shutil.move(str(tmp / "run"), str(tmp / "outputs" / "train" / "run"))


def index_holds_both(tmp: Path) -> None:
    index = (tmp / "outputs" / "index.md").read_text()
    assert "evaluate/svc_static/2026-12-22_10-00-00/report.md" in index and "train/run/eval/" in index, index
    assert index.startswith("# 2 evaluations under outputs"), index.splitlines()[0]
    shutil.rmtree(tmp / "outputs")  # (the rejected-command check of other cases looks for it)

#: A two-batch evaluation of a dummy run (open loop only), and the command that resumes it into {tmp}/ev.
BATCH_ARGS = ["eval.static.episodes=2", "eval.static.steps=4", "eval.static.discard=1", "evaluate.batch_episodes=1",
              "evaluate.controllers=[open_loop]", "evaluate.report=false"]


def batch_files(kind: str) -> Callable[[Path], None]:
    """An interrupted evaluation in ``tmp/ev`` whose finished batch 0 is replaced by another seed's
    (``foreign``), or copied as batch 1 (``duplicate``)."""

    def setup(tmp: Path) -> None:
        from tests.test_evaluate import interrupted_after_first_batch, make_dummy_run

        run = make_dummy_run(tmp, *TINY[2:], tiny=True)
        part = interrupted_after_first_batch(run, [*BATCH_ARGS, f"evaluate.out_dir={tmp}/ev"]) / "partial"
        if kind == "foreign":
            other = interrupted_after_first_batch(run, [*BATCH_ARGS, "seed=1", f"evaluate.out_dir={tmp}/other"]) / "partial"
            shutil.copy(other / "batch_00000_open_loop.h5", part / "batch_00000_open_loop.h5")
        else:
            shutil.copy(part / "batch_00000_open_loop.h5", part / "batch_00001_open_loop.h5")

    return setup


def dynamic_evaluation(edit: Callable[[Path], None]) -> Callable[[Path], None]:
    """A short dynamic evaluation of the untrained controllers in ``tmp/ev`` (run=none), then ``edit(tmp/ev)``."""

    def setup(tmp: Path) -> None:
        from po4ncpa_cli.commands.evaluate import evaluate_run

        evaluate_run("none", [*TINY, "ncpa=dynamic", "eval.dynamic.episodes=1", "eval.dynamic.steps=12",
                              "eval.dynamic.discard=2", "evaluate.controllers=[open_loop,fitting_delay]",
                              "evaluate.report=false", f"evaluate.out_dir={tmp}/ev"], log=lambda *a: None)
        edit(tmp / "ev")

    return setup


def huge_episode_steps(ev: Path) -> None:
    summary = json.loads((ev / "summary.json").read_text())
    summary["config"]["sim"]["episode_steps"] = 100_000_000
    (ev / "summary.json").write_text(json.dumps(summary))


def nan_command(ev: Path) -> None:
    with h5py.File(ev / "episodes_fitting_delay.h5", "r+") as f:
        group = f["episodes"][sorted(f["episodes"])[0]]
        dm = group["dm_coeffs"][()]
        dm[3, 0] = np.nan
        group["dm_coeffs"][...] = dm


def machine_of(gib: float):
    """Inject: the machine has ``gib`` GiB available (what :func:`~po4ncpa_cli.config.budget.available_bytes` says)."""
    return lambda mp, tmp: mp.setattr("po4ncpa_cli.config.budget.available_bytes", lambda: int(gib * 2 ** 30))


def _export_without_config(tmp: Path) -> None:
    from po4ncpa_cli.tools.minari_export import episode_buffers

    write_good_h5(tmp / "bad.h5")
    with h5py.File(tmp / "bad.h5", "r+") as f:
        del f.attrs["config_yaml"]
    episode_buffers([tmp / "bad.h5"])


def checkpoint_reading_env(tmp: Path) -> None:
    """A run written elsewhere (no ``.hydra/``) whose checkpoint's config reads r0 from the environment."""
    from po4ncpa_cli.config import compose, to_yaml

    cfg = compose("train", TINY)
    payload = checkpoint_payload(agent_config_yaml=to_yaml(cfg.agent))
    payload["config_yaml"] = to_yaml(cfg).replace("r0_m: 95.0", "r0_m: ${oc.env:PO4NCPA_TEST_SECRET}")
    assert "oc.env" in payload["config_yaml"]
    write_checkpoint(tmp, payload)


def checkpoint_listing_outside(tmp: Path) -> None:
    """A real two-episode run whose checkpoint lists, as its oldest episode file, a path to a file
    outside the run (rotation would delete it)."""
    from po4ncpa_cli.commands.train import run as train
    from po4ncpa_cli.config import compose
    from po4ncpa_cli.io.checkpoint import load_checkpoint, save_checkpoint

    (tmp / "victim.txt").write_bytes(VICTIM)
    train(compose("train", [*SMALL, "train.episodes=2", f"train.run_dir={tmp}/run"]))
    path = tmp / "run" / "checkpoints" / "latest.pt"
    p = load_checkpoint(path)
    p["trainer"]["files"] = ["../../victim.txt", *p["trainer"]["files"]]
    save_checkpoint(path, p["kind"], p["config_yaml"], p["agent"], p["trainer"])


def secret_nowhere(tmp: Path) -> None:
    """No file under ``tmp`` holds the environment variable's value as a resolved r0."""
    for path in tmp.rglob("*"):
        if path.is_file() and path.suffix in (".yaml", ".json", ".md", ".log"):
            assert "r0_m: 95.0" not in path.read_text(errors="replace"), path


def opaque_lyot_stop(tmp: Path) -> None:
    """The stop of a system whose two bars (1 D wide, centre to edge, opposite) cover the pupil."""
    from po4ncpa_cli.config import compose
    from po4ncpa_cli.optics.system import OpticalSystem

    bar = "width: 1.0, inner_radius: 0, outer_radius: 1.0"
    bars = f"[{{angle_deg: 0, {bar}}}, {{angle_deg: 180, {bar}}}]"
    OpticalSystem.from_config(compose("system", ["telescope=tiny", f"coronagraph.lyot.bars={bars}"])).lyot_stop


def release_locks(tmp: Path) -> None:
    while _HELD_LOCKS:
        _HELD_LOCKS.pop().close()


def nan_loss_at_episode_2(monkeypatch, tmp: Path) -> None:
    from po4ncpa_cli.agents.po4ncpa import Po4ncpaAgent

    original, calls = Po4ncpaAgent.update, []

    def update(self, n_episodes=1):
        losses = original(self, n_episodes)
        calls.append(1)
        return {k: float("nan") for k in losses} if len(calls) == 3 else losses

    monkeypatch.setattr(Po4ncpaAgent, "update", update)


def nan_weights_at_episode_2(monkeypatch, tmp: Path) -> None:
    import torch

    from po4ncpa_cli.agents.po4ncpa import Po4ncpaAgent

    original, calls = Po4ncpaAgent.update, []

    def update(self, n_episodes=1):
        losses = original(self, n_episodes)
        calls.append(1)
        if len(calls) == 3:
            with torch.no_grad():
                next(self.policy.parameters()).fill_(float("inf"))
        return losses

    monkeypatch.setattr(Po4ncpaAgent, "update", update)


def full_disk_after(n_writes: int):
    """From the ``n_writes + 1``-th atomic rename on, the disk is full."""

    def inject(monkeypatch, tmp: Path) -> None:
        original, calls = os.replace, []

        def replace(src, dst):
            calls.append(dst)
            if len(calls) > n_writes:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(dst))
            return original(src, dst)

        monkeypatch.setattr("po4ncpa_cli.io.storage.os.replace", replace)

    return inject


def training_files_intact(min_episode: int) -> Callable[[Path], None]:
    """After a failed training: the latest checkpoint loads, holds finite weights, is at least at
    ``min_episode``; every HDF5 file reads; the log's episodes are 0..n-1; no temporary file."""

    def check(tmp: Path) -> None:
        import csv

        import torch

        from po4ncpa_cli.io.checkpoint import load_checkpoint
        from po4ncpa_cli.io.storage import read_episodes

        run = tmp / "run"
        latest = load_checkpoint(run / "checkpoints" / "latest.pt")
        assert latest["trainer"]["episode"] >= min_episode
        for net in ("policy", "dynamics"):
            assert all(torch.isfinite(v).all() for v in latest["agent"][net].values() if v.is_floating_point())
        for f in (run / "episodes").glob("*.h5"):
            read_episodes(f)
        with open(run / "train_log.csv") as fh:
            episodes = [int(r["episode"]) for r in csv.DictReader(fh)]
        assert episodes == list(range(len(episodes))) and len(episodes) >= min_episode
        assert not list(run.rglob("*.tmp-*"))

    return check


def full_disk_on_replace(monkeypatch, tmp: Path) -> None:
    """Every atomic rename fails as on a full disk (the temporary file is written, then lost)."""

    def replace(src, dst):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(dst))

    monkeypatch.setattr("po4ncpa_cli.io.storage.os.replace", replace)


def earlier_h5_intact(tmp: Path) -> None:
    from po4ncpa_cli.io.storage import read_episodes

    episodes, _ = read_episodes(tmp / "good.h5")
    assert len(episodes) == 1 and episodes[0]["episode"] == 0
    assert not list(tmp.glob("*.tmp-*")), "a temporary file was left behind"


def overwrite_good_h5_on_full_disk(tmp: Path) -> None:
    write_good_h5(tmp / "good.h5", k=0)


def rewrite_good_h5(tmp: Path) -> None:
    write_good_h5(tmp / "good.h5", k=5)


def _env_call(action: str) -> Callable[[Path], None]:
    """An API case on a fresh tiny environment: ``action`` is Python run with ``env`` and ``np``."""
    def call(tmp: Path) -> None:
        from po4ncpa_cli import make_env

        env = make_env(*TINY)
        exec(action, {"env": env, "np": np})  # noqa: S102 - the test's own literal code

    return call


def _env_unchanged_after_bad_reset(tmp: Path) -> None:
    """A refused reset leaves the environment as it was: the episode running before goes on."""
    from po4ncpa_cli import make_env

    env = make_env(*TINY)
    env.reset(seed=3)
    before = env.sim.screens[0].opd.copy()
    with pytest.raises(ValueError):
        env.reset(options={"ncpa_coeffs": np.zeros(4)})
    assert np.array_equal(env.sim.screens[0].opd, before)
    env.step(np.zeros(5))


# --------------------------------------------------------------------------------------------
# The cases (the table of docs/bad-inputs.md, in this order)
# --------------------------------------------------------------------------------------------
NOT_KEY = "is not a config key (check its spelling; `po4ncpa <subcommand> --cfg job` lists them)"
CASES: list[Case] = [
    # ---- configuration: unknown options
    Case("unknown-subcommand", "unknown subcommand", ["frobnicate"],
         "po4ncpa: error: unknown subcommand 'frobnicate'; choose one of: train, evaluate, report, analyze, inspect"),
    Case("hydra-rerun-flag", "Hydra's `--experimental-rerun` with a pickle carrying code (would create a file)",
         ["train", "--experimental-rerun", "{tmp}/config.pickle"],
         "po4ncpa: error: --experimental-rerun is not accepted: po4ncpa reads its configs from the package and from "
         "site configs (local=<name> in conf/local/ or $PO4NCPA_CONF_DIR/local/); choose a subcommand's config with "
         "`po4ncpa <subcommand>`", setup=pickled_code_file, check=no_canary),
    Case("hydra-config-dir-flag", "Hydra's `--config-dir` (another config source)", ["inspect", "--config-dir={tmp}"],
         "po4ncpa: error: --config-dir is not accepted: po4ncpa reads its configs from the package and from site "
         "configs (local=<name> in conf/local/ or $PO4NCPA_CONF_DIR/local/); choose a subcommand's config with "
         "`po4ncpa <subcommand>`"),
    Case("unknown-key", "misspelt key", ["inspect", "telescope.pupil_pixel=64"],
         f"po4ncpa: error: telescope.pupil_pixel {NOT_KEY.replace('(check', '(did you mean telescope.pupil_pixels? check')}"),
    Case("unknown-top-key", "unknown top-level key", ["train", "episodes=3"],
         f"po4ncpa: error: episodes {NOT_KEY.replace('(check', '(did you mean train.episodes? check')}"),
    Case("unknown-option", "unknown option of a config group", ["inspect", "coronagraph=foo"],
         "po4ncpa: error: coronagraph=foo is not an option; choose one of: none, svc, vvc"),
    Case("unknown-sweep-value", "one bad value in a multirun sweep", ["inspect", "-m", "coronagraph=svc,bogus"],
         "po4ncpa: error: coronagraph=bogus is not an option; choose one of: none, svc, vvc"),
    Case("unknown-site-config", "misspelt site config (`conf/local/`)", ["train", "-m", "seed=0,1", "local=slrum"],
         "po4ncpa: error: local=slrum is not an option (there is no conf/local/ directory); site configs live in "
         "conf/local/, see examples/local/README.md"),
    # ---- configuration: wrong types
    Case("type-int", "text for an integer", ["inspect", "telescope.pupil_pixels=abc"],
         "po4ncpa: error: telescope.pupil_pixels: Value 'abc' of type 'str' could not be converted to Integer"),
    Case("type-bool", "text for a boolean", ["inspect", "camera.noise=maybe"],
         "po4ncpa: error: camera.noise: Value 'maybe' is not a valid bool (type str)"),
    Case("type-float-for-int", "fraction for an integer", ["inspect", "sim.episode_steps=1.5"],
         "po4ncpa: error: sim.episode_steps: Value '1.5' of type 'float' could not be converted to Integer"),
    Case("type-untyped-section", "text where a count is expected (section without schema)",
         ["inspect", "inspect.screens=abc"], "po4ncpa: error: inspect.screens='abc' is not allowed: must be an integer in [1, 10000000]"),
    # ---- configuration: out of range
    Case("range-negative", "negative pupil sampling", ["inspect", "telescope.pupil_pixels=-3"],
         "po4ncpa: error: telescope.pupil_pixels=-3 is not allowed: must be an integer in [16, 2048]"),
    Case("range-zero", "zero Fried parameter", ["inspect", "ncpa.r0_m=0"],
         "po4ncpa: error: ncpa.r0_m=0 is not allowed: must be in [1e-06, 1e+06] metres (a smaller r0 overflows Cn^2; at "
         "1e+06 m the NCPA is 0.2 nm)"),
    Case("range-modes", "more modes than the basis has", ["inspect", "dm.n_modes=300"],
         "po4ncpa: error: dm.n_modes=300 is not allowed: must be an integer in [1, 231 - dm.first_noll + 1] "
         "(the basis has Noll indices up to 231)"),
    Case("range-seed", "negative seed", ["train", "seed=-1"],
         "po4ncpa: error: seed=-1 is not allowed: must be a non-negative integer below 2**63"),
    Case("range-device", "unknown device", ["train", "device=tpu"],
         "po4ncpa: error: device='tpu' is not allowed: must be one of auto, cpu, cuda"),
    Case("range-nan", "NaN in the config", ["inspect", "ncpa.r0_m=nan"],
         "po4ncpa: error: ncpa.r0_m=nan is not allowed: must be a finite number"),
    Case("range-inf", "infinite photon flux", ["inspect", "camera.star_photons=inf"],
         "po4ncpa: error: camera.star_photons=inf is not allowed: must be a finite number"),
    Case("range-seed-too-wide", "a seed wider than 64 bits", ["train", "seed=18446744073709551616"],
         "po4ncpa: error: seed=18446744073709551616 is not allowed: must be a non-negative integer below 2**63"),
    Case("range-r0-overflow", "a Fried parameter so small that Cn^2 overflows", ["inspect", "ncpa.r0_m=1e-300"],
         "po4ncpa: error: ncpa.r0_m=1e-300 is not allowed: must be in [1e-06, 1e+06] metres (a smaller r0 overflows "
         "Cn^2; at 1e+06 m the NCPA is 0.2 nm)"),
    Case("range-num-envs-huge", "a million training environments side by side", ["train", "train.num_envs=1000000"],
         "po4ncpa: error: train.num_envs=1000000 is not allowed: must be an integer in [1, 4096]"),
    Case("range-batch-episodes-huge", "a million evaluation episodes at once",
         ["evaluate", "run={tmp}/run", "evaluate.batch_episodes=1000000"],
         "po4ncpa: error: evaluate.batch_episodes=1000000 is not allowed: must be an integer in [1, 4096]",
         setup=run_config_with(lambda c: None)),
    Case("evaluate-agent-override", "an agent setting given to the evaluation of a trained run (its checkpoint's "
         "settings are the ones used)", ["evaluate", "run={tmp}/run", "agent.max_command=10"],
         "po4ncpa: error: agent.max_command=10: the run's agent is trained and evaluated with the settings recorded in "
         "its checkpoint, which an evaluation does not change; train (or fine-tune with init=<run>) with it instead",
         setup=run_config_with(lambda c: None)),
    Case("range-L0-overflow", "an outer scale so small that the von Karman spectrum overflows", ["inspect", "ncpa.L0_m=1e-300"],
         "po4ncpa: error: ncpa.L0_m=1e-300 is not allowed: must be > 0 metres (at least 1e-06 m: a smaller L0 "
         "overflows the von Karman spectrum)"),
    Case("range-ao-L0-overflow", "the AO residuals' outer scale so small that their spectrum overflows",
         ["inspect", "aberrations=elt_like", "aberrations.ao.L0_m=1e-300"],
         "po4ncpa: error: aberrations.ao.L0_m=1e-300 is not allowed: must be > 0 metres (at least 1e-06 m: a smaller L0 "
         "overflows the von Karman spectrum)"),
    Case("range-photons-poisson", "more photons than the Poisson sampler takes", ["inspect", "camera.star_photons=1e20"],
         "po4ncpa: error: camera.star_photons=1e+20 is not allowed: must be null or > 0 and < 1e+18 photons per frame "
         "(what the Poisson sampler takes)"),
    Case("analyze-no-run", "analyze without a directory", ["analyze"],
         "po4ncpa: error: run= is required: an eval directory or an evaluated train run, e.g. po4ncpa analyze "
         "run=outputs/train/svc_dynamic/<time>"),
    Case("analyze-nowhere", "analyze a directory that does not exist", ["analyze", "run={tmp}/nowhere"],
         "po4ncpa: error: run={tmp}/nowhere: no such directory"),
    Case("init-nowhere", "fine-tune from a run that does not exist", ["train", "init={tmp}/nowhere", "train.episodes=1",
                                                                      "hydra.run.dir={tmp}/ft"],
         "po4ncpa: error: init={tmp}/nowhere: no checkpoint {tmp}/nowhere/checkpoints/latest.pt "
         "(train.init_checkpoint=latest)", check=lambda tmp: _absent(tmp / "ft")),
    Case("dark-hole-empty", "a dark-hole region outside the image (8 to 9 lambda/D)",
         ["train", *TINY, "reward=dark_hole", "reward.inner_lambda_d=8", "reward.outer_lambda_d=9"],
         "po4ncpa: error: reward.region=annulus between 8 and 9 lambda/D holds no pixel of the +-5.5 lambda/D image"),
    Case("range-flux-twice", "the star's flux given twice, as photons and as a magnitude",
         ["inspect", "camera.star_photons=1e9", "camera.star_magnitude=3"],
         "po4ncpa: error: camera.star_magnitude=3 is not allowed: must be null or in [-15, 30], and null when "
         "camera.star_photons is set (give one of the two: camera.star_photons=null camera.star_magnitude=<mag>)"),
    Case("range-lwe-no-petals", "a low-wind effect on a pupil without petals",
         ["inspect", "telescope.segmented=false", "aberrations.lwe.rms_nm=50"],
         "po4ncpa: error: aberrations.lwe.rms_nm=50 is not allowed: must be in [0, 1e5] nm (0: off), and 0 on a "
         "circular pupil (telescope.segmented=false has no petals)"),
    Case("range-steps-terabytes", "episodes whose frames would need terabytes", ["inspect", "sim.episode_steps=1000000000"],
         "po4ncpa: error: sim.episode_steps=1000000000 is not allowed: must be an integer in [1, 100000]"),
    Case("range-eval-steps-terabytes", "evaluation episodes whose frames would need terabytes",
         ["evaluate", "run={tmp}/nowhere", "eval.dynamic.steps=1000000000"],
         "po4ncpa: error: eval.dynamic.steps=1000000000 is not allowed: must be an integer in [2, 100000]"),
    Case("range-no-pixel", "a focal plane without a pixel", ["inspect", "camera.field_lambda_d=0.1"],
         "po4ncpa: error: camera.field_lambda_d=0.1 is not allowed: must be in (0, 64] and >= 1 / "
         "camera.pixels_per_lambda_d (at least one pixel each side of the axis)"),
    Case("range-wind-endless", "a wind so fast that the frozen-flow screen could never be drawn",
         ["inspect", "ncpa.wind_speed_m_s=1e9"],
         "po4ncpa: error: ncpa.wind_speed_m_s=1000000000.0 is not allowed: must be in [0, telescope.diameter_m x "
         "camera.frame_rate_hz] m/s (the screen moves at most one pupil diameter a frame)"),
    Case("bool-for-int", "a boolean where an integer is expected", ["train", "agent.action_history=true"],
         "po4ncpa: error: agent.action_history=True is not allowed: must be 1 or 2"),
    Case("bool-for-seed", "a boolean for the seed", ["train", "seed=true"],
         "po4ncpa: error: seed=True is not allowed: must be a non-negative integer below 2**63"),
    Case("shell-completion", "Hydra's shell completion, which cannot complete a console script of several applications",
         ["train", "-sc", "install=bash"],
         "po4ncpa: error: shell completion is not offered: Hydra's completes one application and po4ncpa has one per "
         "subcommand; `po4ncpa <subcommand> --help` lists its groups and keys"),
    Case("shell-completion-query", "the query a completion script would send, before any subcommand",
         ["-sc", "query=bash"],
         "po4ncpa: error: shell completion is not offered: Hydra's completes one application and po4ncpa has one per "
         "subcommand; `po4ncpa <subcommand> --help` lists its groups and keys"),
    Case("optical-agent-range", "an optical-model agent's count out of range",
         ["train", "agent=po4ncpa_optical", "agent.optical.policy_estimates=0"],
         "po4ncpa: error: agent.optical.policy_estimates=0 is not allowed: must be an integer in [1, 16]"),
    Case("unknown-dynamics", "a dynamics model that does not exist", ["train", "agent.dynamics=gp"],
         "po4ncpa: error: agent.dynamics='gp' is not allowed: must be one of cnn, optical"),
    Case("unknown-prediction", "a phase-diversity prediction that does not exist",
         ["evaluate", "run=none", *TINY, "agent=phase_diversity", "agent.prediction=kalman", "evaluate.out_dir={tmp}/run"],
         "po4ncpa: error: agent.prediction='kalman' is not allowed: must be one of auto, none, linear, motion"),
    Case("phase-diversity-window", "a negative phase-diversity window",
         ["evaluate", "run=none", *TINY, "agent=phase_diversity", "agent.window=-1", "evaluate.out_dir={tmp}/run"],
         "po4ncpa: error: agent.window=-1 is not allowed: must be an integer in [0, 64]"),
    Case("observer-misspelt", "a misspelt setting of the optical agent's observer",
         ["train", *TINY, "agent=po4ncpa_optical", "+agent.optical.observer.windw=2", "train.run_dir={tmp}/run"],
         "po4ncpa: error: agent.optical.observer.windw is not a setting of agent=phase_diversity (did you mean window? "
         "the settings: window, frame_decay, history, process_noise_scale, extra_modes, field_model, outer_iterations, "
         "iterations, first_outer_iterations, first_iterations, first_starts, flip_restart, restart_chi2, prior_screens, "
         "prior_scale, probe_nm, gain, prediction, prediction_frames, motion_sequences, motion_frames, model_system, "
         "estimator, estimator_use, lead_rad, guard_frames)"),
    Case("estimator-missing", "a learned estimator file that does not exist",
         ["evaluate", "run=none", *TINY, "agent=phase_diversity", "agent.estimator={tmp}/missing.pt"],
         "po4ncpa: error: agent.estimator={tmp}/missing.pt: no such file (train one with python -m "
         "po4ncpa_cli.tools.train_estimator)"),
    Case("estimator-pickle", "a learned estimator file that is a pickle carrying code",
         ["evaluate", "run=none", *TINY, "agent=phase_diversity", "agent.estimator={tmp}/config.pickle"],
         "po4ncpa: error: agent.estimator={tmp}/config.pickle: not a po4ncpa estimator file (...)",
         setup=pickled_code_file, check=no_canary),
    Case("agent-range-in-sweep", "an agent value out of range in the second job of a sweep",
         ["train", "-m", "agent.h_min=2,0", "hydra.sweep.dir={tmp}/sweep"],
         "po4ncpa: error: agent.h_min=0 is not allowed: must be an integer in [1, 100000]", check=no_sweep_dir),
    Case("eval-range-in-sweep", "an evaluation protocol value out of range in a sweep",
         ["evaluate", "-m", "run={tmp}/nowhere", "eval.static.episodes=1,0", "hydra.sweep.dir={tmp}/sweep"],
         "po4ncpa: error: eval.static.episodes=0 is not allowed: must be an integer in [1, 10000000]", check=no_sweep_dir),
    Case("plus-misspelt-key", "a misspelt key added with `+`", ["train", "+agent.hmin=3"],
         "po4ncpa: error: +agent.hmin: agent.hmin is not a config key, so nothing would read it (did you mean agent.h_min? "
         "check its spelling; `po4ncpa <subcommand> --cfg job` lists them)"),
    Case("force-add-misspelt-key", "a misspelt key forced in with `++`", ["train", "++agent.hmin=3"],
         "po4ncpa: error: ++agent.hmin: agent.hmin is not a config key, so nothing would read it (did you mean "
         "agent.h_min? check its spelling; `po4ncpa <subcommand> --cfg job` lists them)"),
    Case("range-episodes", "zero training episodes", ["train", "train.episodes=0"],
         "po4ncpa: error: train.episodes=0 is not allowed: must be an integer in [1, 10000000]"),
    Case("range-budget", "negative time budget", ["train", "train.max_minutes=-5"],
         "po4ncpa: error: train.max_minutes=-5 is not allowed: must be null or > 0 minutes"),
    Case("range-screens", "zero screens", ["inspect", "inspect.screens=0"],
         "po4ncpa: error: inspect.screens=0 is not allowed: must be an integer in [1, 10000000]"),
    Case("conflicting-flags", "Hydra flags that exclude each other", ["inspect", "-m", "--cfg", "job"],
         "po4ncpa: error: Only one of --run, --multirun, --cfg, --info and --shell_completion can be specified"),
    Case("sweep-name-too-long", "a multirun whose job directory names would exceed 255 bytes",
         ["inspect", "-m", "seed=0,1", "telescope.name=" + "x" * 250],
         "po4ncpa: error: the job directories of this multirun would be named after 272 bytes of overrides (the file "
         "system allows 255): move fixed settings into a config file (experiment=..., local=...) or name the jobs by "
         "number: 'hydra.sweep.subdir=${hydra.job.num}'", shown="po4ncpa inspect -m seed=0,1 telescope.name=<250 x>"),
    # ---- files and directories
    Case("name-too-long", "output directory name longer than the file system allows",
         ["inspect", *TINY, "inspect.screens=1", "hydra.run.dir={tmp}/" + "x" * 300],
         "po4ncpa: error: {tmp}/" + "x" * 300 + ": File name too long", exit=1,
         shown="po4ncpa inspect telescope=tiny ... hydra.run.dir=<300 x>"),
    Case("cwd-deleted", "working directory deleted before the command", ["inspect", *TINY, "inspect.screens=1"],
         "po4ncpa: error: the working directory no longer exists (deleted or unmounted): cd to an existing directory "
         "and rerun", exit=1, setup=deleted_cwd),
    Case("unwritable-output", "output directory that cannot be created",
         ["inspect", *TINY, "inspect.screens=1", "hydra.run.dir=/proc/po4ncpa/x"],
         "po4ncpa: error: /proc/po4ncpa: No such file or directory", exit=1),
    # ---- run directories and checkpoints given to po4ncpa evaluate
    Case("run-missing", "`run=` pointing nowhere", ["evaluate", "run={tmp}/nowhere"],
         "po4ncpa: error: run={tmp}/nowhere: no such directory"),
    Case("run-not-a-run", "`run=` a directory that is not a train run", ["evaluate", "run={tmp}"],
         "po4ncpa: error: run={tmp}: not a train run directory (no .hydra/config.yaml)"),
    Case("run-no-checkpoint", "`run=` a train run without checkpoint", ["evaluate", "run={tmp}/run"],
         "po4ncpa: error: run={tmp}/run: no checkpoint {tmp}/run/checkpoints/best.pt "
         "(evaluate.checkpoint=latest picks latest.pt)", setup=train_run_dir),
    Case("run-yaml-code", "run config carrying a YAML python tag (would create a file)", ["evaluate", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/.hydra/config.yaml: unreadable config (...)", setup=yaml_code_run, check=no_canary),
    Case("run-ckpt-pickled-code", "checkpoint carrying pickled code (would create a file)",
         ["evaluate", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/checkpoints/best.pt: refused: the file holds something other than tensors and "
         "plain data (possibly code), which is never executed (...)", setup=run_with(pickled_code_checkpoint),
         check=no_canary),
    Case("run-ckpt-truncated", "truncated checkpoint", ["evaluate", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/checkpoints/best.pt: truncated or corrupt checkpoint (...)",
         setup=run_with(truncated_checkpoint)),
    Case("run-ckpt-foreign", "someone else's torch checkpoint", ["evaluate", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/checkpoints/best.pt: not a po4ncpa checkpoint", setup=run_with(foreign_checkpoint)),
    Case("run-ckpt-hollow", "po4ncpa checkpoint missing its networks", ["evaluate", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/checkpoints/best.pt: incomplete or malformed po4ncpa checkpoint ('agent_config_yaml')",
         setup=run_with(lambda t: write_checkpoint(t, checkpoint_payload()))),
    Case("run-ckpt-other-system", "checkpoint of a run with another coronagraph (`evaluate.checkpoint=` or copied in)",
         ["evaluate", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/checkpoints/best.pt: trained on another system than this run's config: "
         "coronagraph.type='vvc' (here 'svc')", setup=run_with(checkpoint_of("coronagraph=vvc"))),
    Case("run-config-edited", "run config edited after training (another Fried parameter)", ["evaluate", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/checkpoints/best.pt: trained on another system than this run's config: "
         "ncpa.r0_m=95.0 (here 50.0)", setup=edited_run_config("ncpa.r0_m=50.0")),
    Case("run-config-no-section", "run config without its telescope section", ["evaluate", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/.hydra/config.yaml: section 'telescope' is missing or malformed (Missing key "
         "telescope)", setup=run_config_with(lambda c: c.pop("telescope"))),
    Case("run-config-scalar-section", "run config with a number where the DM section belongs",
         ["evaluate", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/.hydra/config.yaml: section 'dm' is missing or malformed (dm is 3, not a section)",
         setup=run_config_with(lambda c: c.update(dm=3))),
    Case("run-config-broken-interpolation", "run config with an interpolation to nowhere",
         ["evaluate", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/.hydra/config.yaml: section 'ncpa' is missing or malformed (Interpolation key "
         "'nowhere' not found)", setup=run_config_with(lambda c: c["ncpa"].update(r0_m="${nowhere}"))),
    Case("run-config-env-resolver", "received run config whose r0 reads an environment variable (`${oc.env:...}`)",
         ["evaluate", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/.hydra/config.yaml: section 'ncpa' is missing or malformed (...)",
         setup=run_config_with(lambda c: c["ncpa"].update(r0_m="${oc.env:PO4NCPA_TEST_SECRET}")),
         inject=lambda mp, tmp: mp.setenv("PO4NCPA_TEST_SECRET", "95.0"), check=secret_nowhere),
    Case("checkpoint-config-env-resolver", "received run (no `.hydra/`) whose checkpoint's config reads r0 from an "
         "environment variable", ["evaluate", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/checkpoints/latest.pt: section 'ncpa' is missing or malformed (...)",
         setup=checkpoint_reading_env, inject=lambda mp, tmp: mp.setenv("PO4NCPA_TEST_SECRET", "95.0"),
         check=secret_nowhere),
    # ---- po4ncpa train: resuming and training failures
    Case("resume-missing", "`resume=` pointing nowhere", ["train", "resume={tmp}/nowhere"],
         "po4ncpa: error: resume={tmp}/nowhere: no such directory"),
    Case("resume-no-checkpoint", "`resume=` a directory without checkpoint", ["train", "resume={tmp}"],
         "po4ncpa: error: resume={tmp}: no checkpoint to resume from ({tmp}/checkpoints/latest.pt is missing)"),
    Case("resume-pickled-code", "resuming from a checkpoint carrying pickled code (would create a file)",
         ["train", "resume={tmp}/run"],
         "po4ncpa: error: {tmp}/run/checkpoints/latest.pt: refused: the file holds something other than tensors and "
         "plain data (possibly code), which is never executed (...)", setup=run_with(pickled_code_checkpoint, "latest.pt"),
         check=no_canary),
    Case("resume-truncated", "resuming from a truncated checkpoint", ["train", "resume={tmp}/run"],
         "po4ncpa: error: {tmp}/run/checkpoints/latest.pt: truncated or corrupt checkpoint (...)",
         setup=run_with(truncated_checkpoint, "latest.pt")),
    Case("resume-other-config", "resuming with another system", ["train", "resume={tmp}/run", "coronagraph=vvc"],
         "po4ncpa: error: {tmp}/run holds a run trained with coronagraph.type='svc', not 'vvc': resume it with its own "
         "config (po4ncpa train resume={tmp}/run) or train in another directory", setup=resumable_run,
         check=run_record_intact),
    Case("resume-list-difference", "resuming with a list-valued key changed",
         ["train", "resume={tmp}/run", "agent.network.channels=[4,4]"],
         "po4ncpa: error: {tmp}/run holds a run trained with agent.network.channels=[8, 16], not [4, 4]: resume it with "
         "its own config (po4ncpa train resume={tmp}/run) or train in another directory", setup=resumable_run,
         check=run_record_intact),
    Case("resume-multirun-job-dir", "resuming a multirun job directory (its name holds `=` and `,`), with another system",
         ["train", "resume={tmp}/sweep/seed=0,dm.n_modes=5", "coronagraph=vvc"],
         "po4ncpa: error: {tmp}/sweep/seed=0,dm.n_modes=5 holds a run trained with coronagraph.type='svc', not 'vvc': "
         "resume it with its own config (po4ncpa train resume={tmp}/sweep/seed=0,dm.n_modes=5) or train in another "
         "directory", setup=resumable_run_at("sweep/seed=0,dm.n_modes=5")),
    Case("resume-non-ascii-dir", "resuming a run directory with non-ASCII letters and a space, with another system",
         ["train", "resume={tmp}/résumé run", "coronagraph=vvc"],
         "po4ncpa: error: {tmp}/résumé run holds a run trained with coronagraph.type='svc', not 'vvc': resume it with "
         "its own config (po4ncpa train resume='{tmp}/résumé run') or train in another directory",
         setup=resumable_run_at("résumé run")),
    Case("relaunch-other-config", "relaunching into a run directory with another system",
         ["train", *TINY, "ncpa=dynamic", "hydra.run.dir={tmp}/run"],
         "po4ncpa: error: {tmp}/run holds a run trained with ncpa.mode='static', not 'dynamic': resume it "
         "with its own config (po4ncpa train resume={tmp}/run) or train in another directory", setup=resumable_run,
         check=run_record_intact),
    Case("resume-sweep", "`resume=` in a multirun", ["train", "-m", "resume={tmp}/a,{tmp}/b"],
         "po4ncpa: error: resume={tmp}/a,{tmp}/b: resume one run at a time (without -m)"),
    Case("resume-bad-overrides", "resuming a run whose recorded overrides are corrupt", ["train", "resume={tmp}/run"],
         "po4ncpa: error: {tmp}/run/.hydra/overrides.yaml: unreadable (...)", setup=lambda t: corrupt_overrides(t)),
    Case("run-dir-in-use", "a second `po4ncpa train` into a directory in use", ["train", *TINY, "hydra.run.dir={tmp}/run"],
         "po4ncpa: error: {tmp}/run is in use by another po4ncpa train (pid ...); wait for it or use another directory",
         setup=run_dir_in_use, check=release_locks),
    Case("symlinked-train-lock", "a run directory whose `train.lock` is a symbolic link to a file of the user's",
         ["train", *TINY, "hydra.run.dir={tmp}/run"],
         "po4ncpa: error: {tmp}/run/train.lock is a symbolic link; po4ncpa does not follow it (remove it if it is not "
         "yours)", setup=symlinked_lock("train.lock"), check=victim_intact),
    Case("symlinked-eval-lock", "an evaluation directory whose `eval.lock` is a symbolic link to a file of the user's",
         ["evaluate", "run=none", *TINY, "evaluate.out_dir={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval.lock is a symbolic link; po4ncpa does not follow it (remove it if it is not "
         "yours)", setup=symlinked_lock("eval.lock"), check=victim_intact),
    Case("site-default-in-cwd", "a working directory whose `conf/local/default.yaml` names a Hydra callback that "
         "truncates a file of the user's", ["inspect", *TINY, "inspect.screens=1"],
         "po4ncpa: note: {tmp}/conf/local/default.yaml is not applied (a site config applies when named, local=default, "
         "or from $PO4NCPA_CONF_DIR/local/)", exit=0, setup=site_config("default", CALLBACK_SITE_CONFIG + "seed: 7\n"),
         check=site_default_not_applied),
    Case("site-config-callback-not-a-callback", "a named site config whose Hydra callback is `builtins.open` on a "
         "file of the user's", ["inspect", *TINY, "local=site"],
         "po4ncpa: error: hydra.callbacks.grab._target_=builtins.open: cannot be used (Located non-class of type "
         "'builtin_function_or_method' while loading 'builtins.open')", setup=site_config("site", CALLBACK_SITE_CONFIG),
         check=victim_intact),
    Case("hydra-launcher-target", "a launcher `_target_` that is a shell call", ["inspect", "hydra.launcher._target_=os.system"],
         "po4ncpa: error: hydra.launcher._target_=os.system is not one of Hydra's plugins (hydra_plugins.*): refused"),
    Case("hydra-callback-unimportable", "a Hydra callback that cannot be imported",
         ["inspect", "+hydra.callbacks.x._target_=no.such.Thing"],
         "po4ncpa: error: hydra.callbacks.x._target_=no.such.Thing: cannot be used (Error loading 'no.such.Thing': "
         "ModuleNotFoundError(\"No module named 'no'\") Are you sure that module 'no' is installed?)"),
    Case("hydra-callback-nested-target", "a Hydra callback of the right class holding a `_target_` (`builtins.open` "
         "on a file of the user's) among its arguments", ["inspect", *TINY, "local=site"],
         "po4ncpa: error: hydra.callbacks.log.grab._target_: a _target_ inside a Hydra callback is refused (Hydra would "
         "call it)", setup=site_config("site", NESTED_TARGET_SITE_CONFIG), check=victim_intact),
    Case("hydra-callback-other-class", "a Hydra callback that is another class (`subprocess.Popen`)",
         ["inspect", "+hydra.callbacks.x._target_=subprocess.Popen"],
         "po4ncpa: error: hydra.callbacks.x._target_=subprocess.Popen is not a hydra.experimental.callback.Callback: "
         "refused (Hydra would call it)"),
    Case("site-config-unknown-key", "a site config with a key that is not one (`seedd`)", ["inspect", "local=site"],
         "po4ncpa: error: {tmp}/conf/local/site.yaml: seedd is not a config key (check its spelling; `po4ncpa "
         "<subcommand> --cfg job` lists them)", setup=site_config("site", "# @package _global_\nseedd: 7\n")),
    Case("site-config-list", "a site config that is a list", ["inspect", "local=site"],
         "po4ncpa: error: {tmp}/conf/local/site.yaml: a site config is a mapping of keys, not a list",
         setup=site_config("site", "# @package _global_\n- seed=7\n")),
    Case("site-config-no-package", "a site config without its `# @package _global_` line (Hydra would file it where "
         "nothing reads it)", ["inspect", "local=site"],
         "po4ncpa: error: {tmp}/conf/local/site.yaml: a site config starts with the line '# @package _global_' (see "
         "examples/local/README.md)", setup=site_config("site", "seed: 7\n")),
    Case("site-config-alias-bomb", "a site config that is a YAML alias bomb (9 lines, 9**9 strings)",
         ["inspect", "local=site"],
         "po4ncpa: error: {tmp}/conf/local/site.yaml: unreadable site config (YAML alias *a refused: a received config "
         "is plain data, write the values out)", setup=site_config("site", "# @package _global_\n" + ALIAS_BOMB)),
    Case("run-config-alias-bomb", "received run config that is a YAML alias bomb", ["evaluate", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/.hydra/config.yaml: unreadable config (YAML alias *a refused: a received config is "
         "plain data, write the values out)", setup=run_config_bomb),
    Case("foreign-batch-file", "resuming an interrupted evaluation whose `partial/` holds a batch of an evaluation "
         "with another seed", ["evaluate", "run={tmp}/run_open_loop", *BATCH_ARGS, "evaluate.out_dir={tmp}/ev"],
         "po4ncpa: error: {tmp}/ev/partial/batch_00000_open_loop.h5 is not a batch of this evaluation (seed 1, here 0): "
         "remove it (rm '{tmp}/ev/partial/batch_00000_open_loop.h5') and run the same command again to evaluate that "
         "batch anew", setup=batch_files("foreign")),
    Case("duplicated-batch-file", "resuming an interrupted evaluation whose finished batch was copied under the next "
         "index", ["evaluate", "run={tmp}/run_open_loop", *BATCH_ARGS, "evaluate.out_dir={tmp}/ev"],
         "po4ncpa: error: {tmp}/ev/partial/batch_00001_open_loop.h5 is not a batch of this evaluation (batch 0, here 1): "
         "remove it (rm '{tmp}/ev/partial/batch_00001_open_loop.h5') and run the same command again to evaluate that "
         "batch anew", setup=batch_files("duplicate")),
    Case("memory-pupil-pixels", "a pupil grid the machine cannot hold (`telescope.pupil_pixels=2048`, on 16 GiB)",
         ["train", "telescope.pupil_pixels=2048"],
         "po4ncpa: error: this command needs about 108.3 GiB of memory, more than the 16.0 GiB available (largest: the "
         "optical system, 107.1 GiB): reduce telescope.pupil_pixels", inject=machine_of(16)),
    Case("memory-ao-subframes", "1000 AO sub-frames in 64 environments, on 16 GiB",
         ["train", "aberrations.ao.rms_nm=100", "aberrations.ao.subframes=1000", "train.num_envs=64"],
         "po4ncpa: error: this command needs about 25.8 GiB of memory, more than the 16.0 GiB available (largest: one "
         "frame of 64 environments x 1000 AO sub-frames, 24.4 GiB): reduce aberrations.ao.subframes, "
         "telescope.pupil_pixels, train.num_envs", inject=machine_of(16)),
    Case("memory-evaluation", "an evaluation whose system the machine cannot hold, on 16 GiB",
         ["evaluate", "run=none", "telescope.pupil_pixels=1024"],
         "po4ncpa: error: this command needs about 29.7 GiB of memory, more than the 16.0 GiB available (largest: the "
         "optical system, 27.2 GiB): reduce telescope.pupil_pixels", inject=machine_of(16)),
    Case("analyze-run-none", "analyze an evaluation without a trained run (run=none): it wrote 'What the policy does' "
         "for fitting + delay and rewrote report.md", ["analyze", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval/...: an evaluation without a trained run (run=none); po4ncpa analyze reads a "
         "trained policy's evaluation (run=<train run> or its eval directory)",
         setup=summary_edited(lambda s: s.update(run=None)),
         check=lambda tmp: [not any((d / n).exists() for n in ("analysis.md", "analysis.json", "report.md"))
                            or (_ for _ in ()).throw(AssertionError(d)) for d in (tmp / "run" / "eval").iterdir()]),
    Case("analyze-summary-config", "analyze an evaluation whose summary.json records 1e8 frames per episode (the "
         "step responses would never end)", ["analyze", "run={tmp}/ev"],
         "po4ncpa: error: {tmp}/ev/summary.json: its recorded config is not valid (sim.episode_steps=100000000 is not "
         "allowed: must be an integer in [1, 100000])", setup=dynamic_evaluation(huge_episode_steps)),
    Case("analyze-nan-episode", "analyze a dynamic evaluation whose episode file holds a NaN command",
         ["analyze", "run={tmp}/ev"],
         "po4ncpa: error: {tmp}/ev/episodes_fitting_delay.h5: episode 100000 holds NaN or inf in dm_coeffs (expected "
         "finite metres)", setup=dynamic_evaluation(nan_command)),
    Case("count-without-bound", "a period of 1e11 episodes", ["train", "train.checkpoint_every=100000000000"],
         "po4ncpa: error: train.checkpoint_every=100000000000 is not allowed: must be an integer in [1, 10000000]"),
    Case("env-fractional-num-envs", "a fractional number of environments", ["make_env('telescope=tiny', num_envs=2.5)"],
         "ConfigError: num_envs=2.5 is not allowed: must be an integer in [1, 4096]", exit="ConfigError", kind="api",
         call=lambda tmp: __import__("po4ncpa_cli.sim.env", fromlist=["make_env"]).make_env("telescope=tiny", num_envs=2.5)),
    Case("gym-make-episode-steps", "the episode length set through gymnasium.make's overrides (its TimeLimit would cut it)",
         ["gymnasium.make('po4ncpa/SvcStatic-v0', overrides=['telescope=tiny', 'sim.episode_steps=16'])"],
         "ConfigError: sim.episode_steps=16 is refused by gymnasium.make, whose episode length is max_episode_steps "
         "(registered: 20): pass max_episode_steps=16 instead", exit="ConfigError", kind="api",
         call=lambda tmp: __import__("gymnasium").make("po4ncpa/SvcStatic-v0",
                                                       overrides=["telescope=tiny", "sim.episode_steps=16"])),
    Case("minari-export-no-config", "exporting to Minari an episode file without its `config_yaml` attribute",
         ["episode_buffers(['bad.h5'])"],
         "ValueError: {tmp}/bad.h5: no config_yaml attribute (the config of the system its episodes ran on), which the "
         "dataset must carry: export files written by po4ncpa", exit="ValueError", kind="api", call=_export_without_config),
    Case("checkpoint-file-outside-run", "resuming from a checkpoint whose episode-file list names a file outside the run",
         ["train", *SMALL, "train.episodes=4", "hydra.run.dir={tmp}/run"],
         "po4ncpa: error: {tmp}/run/checkpoints/latest.pt lists the episode file '../../victim.txt', not a file name of "
         "the run's episodes/ folder (train_<first>-<last>.h5): refused, nothing is deleted", setup=checkpoint_listing_outside,
         check=victim_intact),
    Case("budget-too-small", "a time budget too small for one episode",
         ["train", *SMALL, "train.max_minutes=0.000001", "hydra.run.dir={tmp}/run"],
         "po4ncpa: error: no episode ran: the budget was spent before the first episode (raise train.max_minutes)"),
    Case("train-nan-loss", "NaN loss in training (injected at episode 2)",
         ["train", *SMALL, "train.episodes=4", "hydra.run.dir={tmp}/run"],
         "po4ncpa: error: training diverged: dynamics loss is nan at episode 2; nothing of it was saved; the last good "
         "checkpoint is {tmp}/run/checkpoints/latest.pt (try a lower agent.dynamics_lr / agent.policy_lr)", exit=1,
         inject=nan_loss_at_episode_2, check=training_files_intact(2)),
    Case("train-inf-weights", "infinite network weights in training (injected at episode 2)",
         ["train", *SMALL, "train.episodes=4", "hydra.run.dir={tmp}/run"],
         "po4ncpa: error: training diverged: a network weight or optimiser state is NaN or inf after episode 2; nothing "
         "of it was saved; the last good checkpoint is {tmp}/run/checkpoints/latest.pt (try a lower agent.dynamics_lr / "
         "agent.policy_lr)", exit=1, inject=nan_weights_at_episode_2, check=training_files_intact(2)),
    Case("train-full-disk", "full disk in the middle of a training (renames fail with ENOSPC from the 9th file on)",
         ["train", *SMALL, "train.episodes=6", "hydra.run.dir={tmp}/run"],
         "po4ncpa: error: ...: No space left on device; files written before are intact (every write is atomic); "
         "free some space and rerun", exit=1, inject=full_disk_after(8), check=training_files_intact(1)),
    Case("sweep-job-fails-joblib", "a job of a multirun (joblib) fails at run time",
         ["evaluate", "-m", "run={tmp}/nowhere", "hydra/launcher=joblib", "hydra.sweep.dir={tmp}/sweep"],
         "po4ncpa: error: run={tmp}/nowhere: no such directory"),
    Case("sweep-job-fails-submitit", "a job of a multirun (submitit) fails at run time",
         ["evaluate", "-m", "run={tmp}/nowhere", "hydra/launcher=submitit_local", "hydra.sweep.dir={tmp}/sweep"],
         "po4ncpa: error: run={tmp}/nowhere: no such directory (Job ... (task: 0) of the sweep)", exit=1,
         marks=[pytest.mark.slow]),  # 27 s: submitit starts a process per job; the joblib case above stays fast
    # ---- episode files given to po4ncpa report (through an evaluation directory)
    Case("report-truncated-h5", "evaluation whose episode files are truncated", ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval/.../episodes_open_loop.h5: unreadable or corrupt HDF5 file (...)",
         setup=evaluation_with(truncated_h5)),
    Case("report-foreign-h5", "evaluation whose episode files have a foreign layout", ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval/.../episodes_open_loop.h5: not a po4ncpa episode file (no /episodes group)",
         setup=evaluation_with(episodes_not_a_group_h5)),
    Case("report-h5-empty-image", "evaluation whose episode files hold an empty image dataset",
         ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval/.../episodes_open_loop.h5: dataset mean_image_noiseless is not one image of "
         "the same shape per episode (shape (0,))", setup=empty_image_in_episode_files),
    # ---- summary.json and train_log.csv given to po4ncpa report
    Case("report-summary-wrong-type", "summary.json with text where a Strehl belongs", ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval/.../summary.json: not a valid po4ncpa evaluation summary "
         "(controllers.open_loop.strehl_percent is 'high', expected a finite number)",
         setup=summary_edited(lambda s: s["controllers"]["open_loop"].update(strehl_percent="high"))),
    Case("report-summary-missing-key", "summary.json without its protocol", ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval/.../summary.json: not a valid po4ncpa evaluation summary (protocol is missing)",
         setup=summary_edited(lambda s: s.pop("protocol"))),
    Case("report-summary-file-outside", "summary.json naming as a controller's episode file a path outside the "
         "evaluation", ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval/.../summary.json: not a valid po4ncpa evaluation summary "
         "(files.fitting is '../../../victim.h5', not a file name of the evaluation directory)",
         setup=summary_edited(lambda s: s["files"].update(fitting="../../../victim.h5"))),
    Case("report-summary-short-list", "summary.json with a per-mode list shorter than the modes",
         ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval/.../summary.json: not a valid po4ncpa evaluation summary "
         "(controllers.fitting.modal_rms_nm has 2 entries, noll_indices 5)",
         setup=summary_edited(lambda s: s["controllers"]["fitting"].update(modal_rms_nm=[0.0, 1.0]))),
    Case("report-summary-not-utf8", "summary.json that is not UTF-8", ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval/.../summary.json: unreadable summary ('utf-8' codec can't decode byte 0xff in "
         "position 0: invalid start byte)", setup=evaluation_file("summary.json", b"\xff\xfe{}")),
    Case("report-log-not-utf8", "train_log.csv that is not UTF-8", ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/train_log.csv: unreadable training log ('utf-8' codec can't decode byte 0xff in "
         "position ...)", setup=evaluation_file("../../train_log.csv", b"episode,frames\n\xff\xfe,1\n")),
    Case("report-log-extra-cells", "train_log.csv with a row longer than its header", ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/train_log.csv: row 2 has more cells than the header",
         setup=evaluation_file("../../train_log.csv", b"episode,frames\n0,20\n1,40,7\n")),
    Case("lyot-stop-opaque", "a Lyot stop whose bars cover the whole pupil",
         ["po4ncpa inspect telescope=tiny 'coronagraph.lyot.bars=[two opposite bars 1 D wide, 0 to 1 D]'"],
         "ConfigError: coronagraph.lyot: the Lyot stop (its diameters, bars, rotation and shift) transmits none of the "
         "pupil; open it (smaller bars, a larger outer_diameter)", kind="api", call=opaque_lyot_stop, exit="ConfigError"),
    # ---- episode files (HDF5), read by po4ncpa_cli.io.storage.read_episodes
    Case("h5-missing", "episode file that does not exist", ["read_episodes('bad.h5')  # no such file"],
         "StorageError: {tmp}/bad.h5: no such episode file", kind="api", call=read_bad_h5, exit="StorageError"),
    Case("h5-empty", "empty episode file", ["read_episodes('bad.h5')"],
         "StorageError: {tmp}/bad.h5: unreadable or corrupt HDF5 file (...)", kind="api", setup=empty_h5,
         call=read_bad_h5, exit="StorageError"),
    Case("h5-truncated", "truncated episode file (half its bytes)", ["read_episodes('bad.h5')"],
         "StorageError: {tmp}/bad.h5: unreadable or corrupt HDF5 file (...)", kind="api", setup=truncated_h5,
         call=read_bad_h5, exit="StorageError"),
    Case("h5-garbage", "random bytes named .h5", ["read_episodes('bad.h5')"],
         "StorageError: {tmp}/bad.h5: unreadable or corrupt HDF5 file (...)", kind="api", setup=random_bytes_h5,
         call=read_bad_h5, exit="StorageError"),
    Case("h5-foreign", "someone else's HDF5 file", ["read_episodes('bad.h5')"],
         "StorageError: {tmp}/bad.h5: not a po4ncpa episode file (schema attribute None)", kind="api",
         setup=foreign_h5, call=read_bad_h5, exit="StorageError"),
    Case("h5-version", "episode file of a future schema version", ["read_episodes('bad.h5')"],
         "StorageError: {tmp}/bad.h5: schema version 99, this po4ncpa reads versions 1 and 2", kind="api",
         setup=future_version_h5, call=read_bad_h5, exit="StorageError"),
    Case("h5-layout", "/episodes is a dataset, not a group", ["read_episodes('bad.h5')"],
         "StorageError: {tmp}/bad.h5: not a po4ncpa episode file (no /episodes group)", kind="api",
         setup=episodes_not_a_group_h5, call=read_bad_h5, exit="StorageError"),
    Case("h5-missing-dataset", "episode without its Strehl dataset", ["read_episodes('bad.h5')"],
         "StorageError: {tmp}/bad.h5: episode 000000 lacks datasets strehl", kind="api",
         setup=missing_dataset_h5, call=read_bad_h5, exit="StorageError"),
    Case("h5-ragged", "datasets of one episode with different lengths", ["read_episodes('bad.h5')"],
         "StorageError: {tmp}/bad.h5: episode 000000 has inconsistent time axes (images: 3, dm_coeffs: 3, "
         "ncpa_coeffs: 3, strehl: 3, reward: 7)", kind="api", setup=ragged_h5, call=read_bad_h5, exit="StorageError"),
    Case("h5-write-full-disk", "overwriting an episode file on a full disk",
         ["write_episodes('good.h5', ...)"],
         "OSError: [Errno 28] No space left on device: '{tmp}/good.h5'", kind="api",
         setup=overwrite_good_h5_on_full_disk, inject=full_disk_on_replace, call=rewrite_good_h5,
         check=earlier_h5_intact, exit="OSError"),
    # ---- checkpoints, read by po4ncpa_cli.io.checkpoint.load_checkpoint (weights_only)
    Case("ckpt-pickled-code", "checkpoint carrying pickled code (would create a file)", ["load_checkpoint(...)"],
         "CheckpointError: {tmp}/run/checkpoints/latest.pt: refused: the file holds something other than tensors "
         "and plain data (possibly code), which is never executed (...)", kind="api",
         setup=pickled_code_checkpoint, call=load_bad_checkpoint, check=no_canary, exit="CheckpointError"),
    Case("ckpt-raw-pickle", "plain pickle (not a torch file) carrying code", ["load_checkpoint(...)"],
         "CheckpointError: {tmp}/run/checkpoints/latest.pt: refused: the file holds something other than tensors "
         "and plain data (possibly code), which is never executed (...)", kind="api",
         setup=raw_pickle_checkpoint, call=load_bad_checkpoint, check=no_canary, exit="CheckpointError"),
    Case("ckpt-truncated", "truncated checkpoint (half its bytes)", ["load_checkpoint(...)"],
         "CheckpointError: {tmp}/run/checkpoints/latest.pt: truncated or corrupt checkpoint (...)", kind="api",
         setup=truncated_checkpoint, call=load_bad_checkpoint, exit="CheckpointError"),
    Case("ckpt-garbage", "random bytes named latest.pt", ["load_checkpoint(...)"],
         "CheckpointError: {tmp}/run/checkpoints/latest.pt: ...", kind="api",
         setup=garbage_checkpoint, call=load_bad_checkpoint, exit="CheckpointError"),
    Case("ckpt-foreign", "someone else's torch checkpoint", ["load_checkpoint(...)"],
         "CheckpointError: {tmp}/run/checkpoints/latest.pt: not a po4ncpa checkpoint", kind="api",
         setup=foreign_checkpoint, call=load_bad_checkpoint, exit="CheckpointError"),
    Case("ckpt-nan-weights", "a checkpoint whose policy weights are NaN (the evaluation died on the first DM command)",
         ["evaluate run={tmp}/run"],
         "CheckpointError: {tmp}/run/checkpoints/latest.pt: holds non-finite values (NaN or infinity) in "
         "agent/policy/weight: a training writes none (it stops at the last good checkpoint when it diverges), so "
         "this file was changed", kind="api", call=load_bad_checkpoint, exit="CheckpointError",
         setup=lambda tmp: write_checkpoint(tmp, checkpoint_payload(
             action_scale=__import__("torch").ones(3), policy={"weight": __import__("torch").full((2, 2), float("nan"))}))),
    Case("h5-pickled-code", "episode file holding a pickle in an attribute and a dataset", ["read_episodes('bad.h5')"],
         "read as bytes, never unpickled", kind="api", setup=pickled_code_h5, check=no_canary, exit="0 (data)",
         call=lambda tmp: _read_pickled_h5(tmp)),
    # ---- the environment API (po4ncpa_cli.make_env)
    Case("env-step-before-reset", "step() before any reset()", ["env.step(np.zeros(5))"],
         "ResetNeeded: call reset() before step()", kind="api", call=_env_call("env.step(np.zeros(5))"),
         exit="ResetNeeded"),
    Case("env-nan-ncpa", "NaN in the NCPA given to reset()", ["env.reset(options={'ncpa_coeffs': np.full(5, np.nan)})"],
         "ValueError: ncpa_coeffs contains NaN or inf; expected finite metres", kind="api",
         call=_env_call("env.reset(options={'ncpa_coeffs': np.full(5, np.nan)})"), exit="ValueError"),
    Case("env-ncpa-shape", "NCPA of the wrong shape given to reset()", ["env.reset(options={'ncpa_coeffs': np.zeros(4)})"],
         "ValueError: ncpa_coeffs has shape (4,); expected (5,) metres", kind="api",
         call=_env_call("env.reset(options={'ncpa_coeffs': np.zeros(4)})"), check=_env_unchanged_after_bad_reset,
         exit="ValueError"),
    Case("env-action-shape", "an action of shape (5, 1) instead of (5,)", ["env.reset(); env.step(np.zeros((5, 1)))"],
         "ValueError: action has shape (5, 1); expected (5,) metres, one command per mode", kind="api",
         call=_env_call("env.reset(); env.step(np.zeros((5, 1)))"), exit="ValueError"),
    # ---- round four: folders and files someone else wrote
    Case("train-their-folder", "a training aimed at an existing folder of someone else's files (named like a run's)",
         ["train", *TINY, "hydra.run.dir={tmp}/theirs"],
         "po4ncpa: error: {tmp}/theirs holds files po4ncpa train did not write (.hydra, checkpoints, data.tmp-123 and 4 "
         "more); po4ncpa train writes only into a new or empty directory or its own: choose another "
         "directory", setup=their_folder, check=their_folder_intact),
    Case("train-their-run-dir", "the same folder as `train.run_dir`", ["train", *TINY, "train.run_dir={tmp}/theirs"],
         "po4ncpa: error: {tmp}/theirs holds files po4ncpa train did not write (.hydra, checkpoints, data.tmp-123 and 4 "
         "more); po4ncpa train writes only into a new or empty directory or its own: choose another "
         "directory", setup=their_folder, check=their_folder_intact),
    Case("inspect-their-folder", "inspect's figures aimed at a folder of someone else's (they overwrote its `.hydra/`)",
         ["inspect", *TINY, "hydra.run.dir={tmp}/theirs"],
         "po4ncpa: error: {tmp}/theirs holds files po4ncpa inspect did not write (.hydra, checkpoints, data.tmp-123 and "
         "4 more); po4ncpa inspect writes only into a new or empty directory or its own: choose another directory",
         setup=their_folder, check=their_folder_intact),
    Case("train-root-dir", "a training aimed at the file system's root", ["train", *TINY, "hydra.run.dir=/"],
         "po4ncpa: error: / holds files po4ncpa train did not write (...); po4ncpa train writes only into a new or "
         "empty directory or its own: choose another directory"),
    Case("resume-linked-episodes", "resuming a run whose `episodes/` is a symbolic link to someone else's folder",
         ["train", "resume={tmp}/run"],
         "po4ncpa: error: {tmp}/run/episodes is a symbolic link; po4ncpa writes and cleans a run's episodes/ only inside "
         "the run directory (replace the link by the folder itself)",
         setup=resumable_run_linking("episodes"), check=their_folder_intact),
    Case("resume-linked-records", "resuming a run whose `.hydra/` is a symbolic link to someone else's folder",
         ["train", "resume={tmp}/run"],
         "po4ncpa: error: {tmp}/run/.hydra is a symbolic link; po4ncpa writes and cleans a run's .hydra/ only inside "
         "the run directory (replace the link by the folder itself)",
         setup=resumable_run_linking(".hydra"), check=their_folder_intact),
    Case("evaluate-their-summary", "an evaluation aimed at a folder of someone else's holding a summary.json and a "
         "`partial/` (it used to delete `partial/`)",
         ["evaluate", "run=none", *TINY, "evaluate.out_dir={tmp}/theirs"],
         "po4ncpa: error: {tmp}/theirs holds a finished evaluation (summary.json): choose another evaluate.out_dir",
         setup=their_summary, check=their_folder_intact),
    Case("evaluate-their-folder", "an evaluation aimed at a folder of someone else's (it used to delete their "
         "`*.tmp-*` files first)", ["evaluate", "run=none", *TINY, "evaluate.out_dir={tmp}/theirs"],
         "po4ncpa: error: {tmp}/theirs is not empty and holds no evaluation (no config.yaml): choose another "
         "evaluate.out_dir", setup=their_folder, check=their_folder_intact),
    Case("report-summary-controller-path", "summary.json whose controller is named like a path outside the evaluation "
         "(its FITS files were written there)", ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval/.../summary.json: not a valid po4ncpa evaluation summary (controller name "
         "'../../x/pwn' is not allowed: 1-64 ASCII letters, digits, _ or -, starting with a letter or a digit)",
         setup=summary_edited(lambda s: s["controllers"].update({"../../x/pwn": s["controllers"].pop("fitting")})
                              or s["files"].update({"../../x/pwn": s["files"].pop("fitting")})
                              or s.update(controller_order=[n if n != "fitting" else "../../x/pwn"
                                                            for n in s["controller_order"]])),
         check=no_pwn_dir),
    Case("report-summary-absolute-name", "summary.json whose agent is an absolute path",
         ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval/.../summary.json: not a valid po4ncpa evaluation summary (controller name "
         "'/abs/dir/pwn' is not allowed: 1-64 ASCII letters, digits, _ or -, starting with a letter or a digit)",
         setup=summary_edited(lambda s: s.update(agent="/abs/dir/pwn")), check=no_pwn_dir),
    Case("report-summary-run-elsewhere", "summary.json of an evaluation outside its run naming another folder as its run "
         "(the report plotted that folder's CSV)", ["report", "run={tmp}/moved"], "", exit=0,
         setup=evaluation_naming_another_run, check=no_training_curve_from_elsewhere),
    Case("report-summary-nan", "summary.json with NaN for a Strehl", ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval/.../summary.json: not a valid po4ncpa evaluation summary "
         "(controllers.open_loop.strehl_percent is nan, expected a finite number)",
         setup=summary_edited(lambda s: s["controllers"]["open_loop"].update(strehl_percent=float("nan")))),
    Case("report-summary-coronagraph", "summary.json of a coronagraph po4ncpa does not know", ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval/.../summary.json: not a valid po4ncpa evaluation summary (coronagraph is "
         "'apodizer', expected one of svc, vvc, none)", setup=summary_edited(lambda s: s.update(coronagraph="apodizer"))),
    Case("report-summary-ncpa-mode", "summary.json of an NCPA mode po4ncpa does not know", ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval/.../summary.json: not a valid po4ncpa evaluation summary (ncpa_mode is "
         "'chaotic', expected one of static, dynamic)", setup=summary_edited(lambda s: s.update(ncpa_mode="chaotic"))),
    Case("report-summary-deep", "summary.json nested 200 000 deep", ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval/.../summary.json: unreadable summary (nested deeper than Python's JSON reader "
         "goes)", setup=evaluation_file("summary.json", b"[" * 200_000 + b"]" * 200_000)),
    Case("report-summary-huge-integer", "summary.json holding a 5000-digit integer", ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval/.../summary.json: unreadable summary (Exceeds the limit (4300 digits) for "
         "integer string conversion...)",
         setup=evaluation_file("summary.json", b"{\"schema\": " + b"7" * 5000 + b"}")),
    Case("override-unreadable", "an override Hydra's lexer cannot read (an unclosed list)", ["inspect", "seed=[1,2"],
         "po4ncpa: error: 'seed=[1,2' is not an override Hydra can read (no viable alternative at input '[1,2'): "
         "write key=value, and quote a value that holds spaces, quotes, brackets or commas, e.g. "
         "'telescope.name=\"My telescope\"'"),
    Case("override-space-in-key", "an override with a space before its `=` (Hydra: LexerNoViableAltException alone)",
         ["inspect", "a b=1"],
         "po4ncpa: error: 'a b=1' is not an override Hydra can read (token recognition error at: ' '): write "
         "key=value, and quote a value that holds spaces, quotes, brackets or commas, e.g. "
         "'telescope.name=\"My telescope\"'"),
    Case("override-no-key", "an override without a key", ["inspect", "=3"],
         "po4ncpa: error: '=3' is not an override: it names no key (write key=value)"),
    Case("site-config-duplicate-key", "a site config holding a key twice (the line named only YAML's context)",
         ["inspect", "local=dup"],
         "po4ncpa: error: found duplicate key seed ({tmp}/conf/local/dup.yaml, line 3, column 1)",
         setup=site_config("dup", "# @package _global_\nseed: 1\nseed: 2\n")),
    Case("multirun-endless", "a multirun of 100 000 jobs (its checks used to compose each, ~14 h without a line)",
         ["inspect", "-m", "seed=range(0,100000)"],
         "po4ncpa: error: seed=range(0,100000): this multirun has more than 1000 jobs; at most 1000 (split the sweep "
         "into several multiruns)"),
    Case("range-r0-huge", "a Fried parameter of 1e308 m (a traceback)", ["inspect", "ncpa.r0_m=1e308"],
         "po4ncpa: error: ncpa.r0_m=1e+308 is not allowed: must be in [1e-06, 1e+06] metres (a smaller r0 overflows "
         "Cn^2; at 1e+06 m the NCPA is 0.2 nm)"),
    Case("range-diameter-huge", "a telescope 1e308 m across", ["inspect", "telescope.diameter_m=1e308"],
         "po4ncpa: error: telescope.diameter_m=1e+308 is not allowed: must be in (0, 1000] metres"),
    # ---- round four: pages that escape what they show
    Case("report-html-in-summary", "summary.json whose run, checkpoint and telescope name carry <script>, "
         "<img onerror>, a remote image and a javascript: link", ["report", "run={tmp}/run"], "", exit=0,
         setup=summary_edited(hostile_texts), check=pages_inert),
    Case("report-backtick-pipe-in-table", "analysis.json whose controller name carries a |, backticks and "
         "<img onerror> (a table cell, a code span)", ["report", "run={tmp}/run"], "", exit=0,
         setup=analysis_breaker, check=tables_whole),
    Case("report-index-javascript-folder", "a directory of runs whose run folder is named javascript:alert(1)",
         ["report", "run={tmp}/runs"], "", exit=0, setup=run_in_folder("javascript:alert(1)"),
         check=index_links_relative),
    Case("report-index-csv-formula", "a directory of runs whose run folder is named =1+2 (a spreadsheet formula "
         "in index.csv)", ["report", "run={tmp}/runs"], "", exit=0, setup=run_in_folder("=1+2"),
         check=csv_cells_quoted),
    Case("report-fits-non-ascii", "summary.json whose telescope name is not ASCII and holds a newline",
         ["report", "run={tmp}/run"],
         "po4ncpa: note: {tmp}/run/eval/.../fits: FITS headers hold printable ASCII and finite numbers only: "
         "TELCONF 'Télescope\\nESO' as 'Telescope ESO'", exit=0,
         setup=summary_edited(lambda s: s["config"]["telescope"].update(name="Télescope\nESO")), check=fits_verify),
    Case("report-fits-nan", "episode files whose lambda/D attribute is NaN (a FITS header value)",
         ["report", "run={tmp}/run"],
         "po4ncpa: note: {tmp}/run/eval/.../fits: FITS headers hold printable ASCII and finite numbers only: "
         "LAMBDAD nan as undefined", exit=0, setup=nan_in_episode_attrs, check=fits_verify),
    Case("report-deep-tree", "a directory of runs with a chain of 1100 folders (Path.rglob: RecursionError)",
         ["report", "run={tmp}/runs"],
         "po4ncpa: error: run={tmp}/runs: folders nest more than 32 levels below it (first: {tmp}/runs/a/...); "
         "name a folder nearer the runs", setup=deep_tree, check=deep_tree_removed),
    # ---- round four: HDF5 and other files from elsewhere are data, never a way out
    Case("h5-external-storage", "episode file whose mean_psf keeps its data in a text file of the user's (HDF5 "
         "external storage)", ["read_episodes('bad.h5')"],
         "StorageError: {tmp}/bad.h5: dataset /episodes/000000/mean_psf keeps its data in external files "
         "({tmp}/secret.txt, ...); a received episode file must hold its own data", kind="api",
         setup=external_storage_h5, call=read_bad_h5, check=secret_intact, exit="StorageError"),
    Case("h5-external-link", "episode file whose mean_psf is an external link to another HDF5 file",
         ["read_episodes('bad.h5')"],
         "StorageError: {tmp}/bad.h5: /episodes/000000/mean_psf is an external link to {tmp}/secret.h5:/x; a received "
         "episode file must be self-contained, po4ncpa follows no link out of it", kind="api",
         setup=external_link_h5, call=read_bad_h5, check=secret_intact, exit="StorageError"),
    Case("h5-soft-link", "episode file holding a soft link", ["read_episodes('bad.h5')"],
         "StorageError: {tmp}/bad.h5: /episodes/000000/mean_psf is a soft link to /episodes/000000/strehl; the episode "
         "layout has no links (a received file must be self-contained)", kind="api", setup=soft_link_h5,
         call=read_bad_h5, exit="StorageError"),
    Case("h5-virtual", "episode file with a virtual dataset (data of another file)", ["read_episodes('bad.h5')"],
         "StorageError: {tmp}/bad.h5: dataset /episodes/000000/residual_rms is virtual (its data are in other files); "
         "a received episode file must hold its own data", kind="api", setup=virtual_h5, call=read_bad_h5,
         check=secret_intact, exit="StorageError"),
    Case("h5-gzip-bomb", "episode file of 0.3 MB whose frames inflate to 240 MiB", ["read_episodes('bad.h5')"],
         "StorageError: {tmp}/bad.h5: its datasets declare ... bytes (the largest: /episodes/000000/images, shape "
         "(60, 1024, 1024) float32), more than a ...-byte episode file holds (at most ... bytes: 100 times its size "
         "plus 64 MiB)", kind="api", setup=gzip_bomb_h5, call=read_bad_h5, exit="StorageError"),
    Case("h5-declared-huge", "episode file declaring a (100000, 100000) dataset without data",
         ["read_episodes('bad.h5')"],
         "StorageError: {tmp}/bad.h5: its datasets declare ... bytes (the largest: /episodes/000000/extra, shape "
         "(100000, 100000) float64), more than a ...-byte episode file holds (at most ... bytes: 100 times its size "
         "plus 64 MiB)", kind="api", setup=declared_huge_h5, call=read_bad_h5, exit="StorageError"),
    Case("h5-float16", "episode file with a float16 Strehl", ["read_episodes('bad.h5')"],
         "StorageError: {tmp}/bad.h5: dataset /episodes/000000/strehl has dtype float16, the layout's float32 or "
         "float64", kind="api", setup=float16_h5, call=read_bad_h5, exit="StorageError"),
    Case("h5-off-layout-shape", "episode file whose NCPA has 100000 modes, its DM 5", ["read_episodes('bad.h5')"],
         "StorageError: {tmp}/bad.h5: dataset /episodes/000000/ncpa_coeffs has shape (3, 100000), the file's layout "
         "gives it (3, 5) (frame, mode; lengths from /episodes/000000/images, /episodes/000000/dm_coeffs)",
         kind="api", setup=off_layout_shape_h5, call=read_bad_h5, exit="StorageError"),
    Case("h5-fifo", "a FIFO named like an episode file", ["read_episodes('bad.h5')"],
         "StorageError: {tmp}/bad.h5: not a regular file (a FIFO); po4ncpa reads only regular files", kind="api",
         setup=fifo_h5, call=read_bad_h5, exit="StorageError"),
    Case("report-h5-external-storage", "evaluation whose episode files keep mean_psf in a text file of the user's",
         ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval/.../episodes_open_loop.h5: dataset /episodes/000000/mean_psf keeps its data "
         "in external files ({tmp}/secret.txt, ...); a received episode file must hold its own data",
         setup=evaluation_with(external_storage_h5), check=secret_intact),
    Case("report-h5-external-link", "evaluation whose episode files link mean_psf to another HDF5 file",
         ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval/.../episodes_open_loop.h5: /episodes/000000/mean_psf is an external link to "
         "{tmp}/secret.h5:/x; a received episode file must be self-contained, po4ncpa follows no link out of it",
         setup=evaluation_with(external_link_h5), check=secret_intact),
    Case("report-h5-fifo", "evaluation whose episode files are FIFOs", ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval/.../episodes_open_loop.h5: not a regular file (a FIFO); po4ncpa reads only "
         "regular files", setup=fifo_episode_files),
    Case("resume-fifo-overrides", "resuming a run whose `.hydra/overrides.yaml` is a FIFO (the resume hung)",
         ["train", "resume={tmp}/run"],
         "po4ncpa: error: {tmp}/run/.hydra/overrides.yaml: not a regular file (a FIFO); po4ncpa reads only regular "
         "files", setup=lambda tmp: resumable_run(tmp) or (tmp / "run/.hydra/overrides.yaml").unlink()
         or os.mkfifo(tmp / "run/.hydra/overrides.yaml")),
    Case("report-summary-fifo", "an evaluation whose summary.json is a FIFO (the report said there was no evaluation)",
         ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval/.../summary.json: not a regular file (a FIFO); po4ncpa reads only regular files",
         setup=fifo_at("summary.json")),
    Case("api-episodes-fifo", "`load_episodes` of a FIFO (it said: no such file or directory)",
         ["api.load_episodes('bad.h5')"],
         "StorageError: {tmp}/bad.h5: not a regular file (a FIFO); po4ncpa reads only regular files", kind="api",
         setup=fifo_h5, exit="StorageError",
         call=lambda tmp: __import__("po4ncpa_cli.api", fromlist=["api"]).load_episodes(tmp / "bad.h5")),
    Case("api-path-type", "`load_episodes` given a number for its path (a bare TypeError of pathlib)",
         ["api.load_episodes(123)"],
         "TypeError: load_episodes(path) is a path (a str or a pathlib.Path), not int 123", kind="api", exit="TypeError",
         call=lambda tmp: __import__("po4ncpa_cli.api", fromlist=["api"]).load_episodes(123)),
    Case("api-override-type", "`train` given a number as an override (an AttributeError of Hydra's parser)",
         ["api.train(7)"],
         "TypeError: train: each is a string (an override such as 'coronagraph=vvc', a name), not int 7", kind="api",
         exit="TypeError", call=lambda tmp: __import__("po4ncpa_cli.api", fromlist=["api"]).train(7)),
    Case("api-datasets-string", "`load_episodes` given one dataset name as a string (it read its letters as names)",
         ["api.load_episodes('bad.h5', datasets='images')"],
         "TypeError: load_episodes(datasets=...) is a list of strings, not one string 'images'", kind="api",
         exit="TypeError",
         call=lambda tmp: __import__("po4ncpa_cli.api", fromlist=["api"]).load_episodes(tmp / "x.h5", datasets="images")),
    Case("report-log-fifo", "train_log.csv that is a FIFO", ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/train_log.csv: not a regular file (a FIFO); po4ncpa reads only regular files",
         setup=fifo_at("../../train_log.csv")),
    Case("report-through-a-link", "the report of an evaluation the user names through a symbolic link of its own "
         "(followed: the user's choice; a link inside a received folder is not)", ["report", "run={tmp}/link"], "",
         exit=0, setup=lambda tmp: (tmp / "link").symlink_to(evaluated_run(tmp), target_is_directory=True),
         check=lambda tmp: [(d / "report.md").read_text() for d in (tmp / "run" / "eval").iterdir()]),
    Case("report-latest-future-dated", "`run=latest` with an evaluation dated in 2100 (unpacked from an archive): it "
         "was the latest until then", ["report", "run=latest"], "", exit=0, setup=evaluations_one_future_dated,
         check=latest_is_not_the_future_one),
    Case("report-analysis-wrong-type", "analysis.json with text where a step gain belongs (never checked before)",
         ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval/.../analysis.json: not a valid po4ncpa analysis (controllers.x.step_gain_min "
         "is 'low', expected a finite number)",
         setup=evaluation_file("analysis.json", json.dumps({"controllers": {"x": {
             "step_gain_median": 1.0, "step_gain_min": "low", "step_gain_max": 1.1, "step_sign_right": 5,
             "step_cases": 5, "step_settle_median": 2, "step_never_settled": 0}}}).encode())),
    Case("report-analysis-missing-key", "analysis.json without its controllers", ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval/.../analysis.json: not a valid po4ncpa analysis (controllers is missing)",
         setup=evaluation_file("analysis.json", b"{}")),
    Case("report-outputs-loose-evaluations", "`report run=outputs` where `run=none` evaluations sit in "
         "`outputs/evaluate/` (left out without a word; the page titled 'The paper's four experiments')",
         ["report", "run={tmp}/outputs"], "", exit=0, setup=outputs_with_a_loose_evaluation, check=index_holds_both),
    Case("report-fits-symlink", "evaluation whose fits/ is a symbolic link to a folder of the user's",
         ["report", "run={tmp}/run"],
         "po4ncpa: error: {tmp}/run/eval/.../fits is a symbolic link; po4ncpa writes open_loop_coronagraphic.fits only "
         "into the folder itself, never through a link (replace the link by a real folder or file)",
         setup=linked_fits_folder, check=victim_folder_intact),
]


def _read_pickled_h5(tmp: Path) -> None:
    from po4ncpa_cli.io.storage import read_episodes

    episodes, attrs = read_episodes(tmp / "bad.h5")
    assert isinstance(attrs["config_yaml"], (bytes, np.void)) and "extra" in episodes[0]
    raise _DataOnly("read as bytes, never unpickled")


class _DataOnly(Exception):
    """Raised by an api case that succeeds on purpose, to show what the caller gets."""


# --------------------------------------------------------------------------------------------
# Running a case
# --------------------------------------------------------------------------------------------
def expected_pattern(case: Case, tmp: Path) -> re.Pattern:
    text = case.sees.replace("{tmp}", str(tmp))
    return re.compile("^" + ".*".join(re.escape(part) for part in text.split("...")) + "$")


def run_cli(args: list[str], capfd) -> tuple[int, str, str]:
    from po4ncpa_cli.cli import main

    argv = sys.argv[:]
    capfd.readouterr()
    try:
        main(args)
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    finally:
        sys.argv = argv
    out = capfd.readouterr()
    return code, out.out, out.err


def _params():
    return [pytest.param(c, id=c.id, marks=c.marks) for c in CASES]


@pytest.mark.parametrize("case", _params())
def test_bad_input(case: Case, tmp_path, monkeypatch, capfd):
    monkeypatch.chdir(tmp_path)
    if case.setup:
        case.setup(tmp_path)
    if case.inject:
        case.inject(monkeypatch, tmp_path)
    pattern = expected_pattern(case, tmp_path)
    if case.kind == "api":
        with pytest.raises(Exception) as err:
            case.call(tmp_path)
        exc = err.value
        line = str(exc) if isinstance(exc, _DataOnly) else f"{type(exc).__name__}: {exc}"
        assert "\n" not in line
        assert pattern.match(line), f"{line!r} does not match {case.sees!r}"
        if case.exit not in ("0 (data)",):
            assert type(exc).__name__ == case.exit
    else:
        args = [a.replace("{tmp}", str(tmp_path)) for a in case.args]
        code, out, err = run_cli(args, capfd)
        assert code == case.exit, (code, err[-2000:])
        assert "Traceback" not in out + err
        lines = [line for line in err.splitlines() if line.strip()]
        first = lines[0] if lines else ""
        assert pattern.match(first), f"{first!r} does not match {case.sees!r}"
        if case.id != "unknown-subcommand":  # that one is followed by the usage text
            assert len(lines) == (1 if case.sees else 0), lines  # "": a case that now runs safely, in silence
        if case.exit == 2:
            assert not (tmp_path / "outputs").exists(), "a rejected command left a run directory behind"
    if case.check:
        case.check(tmp_path)


#: Every command that writes into a folder, aimed at someone else's (``{tmp}/theirs``).
WRITERS = [["train", *TINY, "hydra.run.dir={tmp}/theirs"], ["train", *TINY, "train.run_dir={tmp}/theirs"],
           ["train", "resume={tmp}/theirs"], ["evaluate", "run=none", *TINY, "evaluate.out_dir={tmp}/theirs"],
           ["evaluate", "run={tmp}/theirs", *TINY], ["report", "run={tmp}/theirs"], ["analyze", "run={tmp}/theirs"],
           ["inspect", *TINY, "hydra.run.dir={tmp}/theirs"]]


def test_no_command_writes_into_a_folder_of_someone_elses(tmp_path, monkeypatch, capfd):
    """Each command that writes into a folder, aimed at a folder of someone else's files named like
    a run's and an evaluation's (:data:`THEIRS`): it refuses in one line or writes elsewhere, and
    every file there is byte-identical afterwards, with nothing added."""
    monkeypatch.chdir(tmp_path)
    their_folder(tmp_path)
    for args in WRITERS:
        code, out, err = run_cli([a.replace("{tmp}", str(tmp_path)) for a in args], capfd)
        assert "Traceback" not in out + err, (args, err[-2000:])
        their_folder_intact(tmp_path)


def test_report_of_an_evaluation_without_the_agent(tmp_path):
    """``evaluate.controllers`` without the run's agent is a valid evaluation: its report (and
    every later one on the run) is written, about the controllers it has."""
    from po4ncpa_cli.commands.evaluate import evaluate_run
    from po4ncpa_cli.config import compose, to_yaml
    from po4ncpa_cli.report.markdown import report_path

    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "config.yaml").write_text(to_yaml(compose("train", [*TINY, "agent=open_loop"])))
    eval_dir, summary = evaluate_run(run, ["eval.static.episodes=1", "eval.static.steps=3", "eval.static.discard=1",
                                           "evaluate.controllers=[fitting]"], log=lambda *a: None)
    assert list(summary["controllers"]) == ["fitting"] and (eval_dir / "report.md").is_file()
    assert report_path(run) == [eval_dir / "report.md"]
    assert "| fitting | " in (eval_dir / "report.md").read_text()


def test_pickled_code_cases_are_live(tmp_path):
    """The crafted pickles do run code when loaded unsafely, so the cases above can fail."""
    import torch

    pickled_code_checkpoint(tmp_path)
    torch.load(tmp_path / "run" / "checkpoints" / "latest.pt", weights_only=False)
    assert canary(tmp_path).exists()
    canary(tmp_path).unlink()
    pickled_code_h5(tmp_path)
    with h5py.File(tmp_path / "bad.h5", "r") as f:
        pickle.loads(f.attrs["config_yaml"].tobytes())
    assert canary(tmp_path).exists()


@pytest.mark.slow  # 13 s; the fast suite keeps the injected full-disk cases (train-full-disk and others)
@pytest.mark.skipif(shutil.which("unshare") is None or os.geteuid() != 0, reason="needs unshare and root for a tmpfs")
def test_real_full_disk_is_one_line(tmp_path):
    """A real full disk (a 16 KiB tmpfs in a private mount namespace): one line, exit 1."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    script = (f"mount -t tmpfs -o size=16k tmpfs {mnt} && "
              f"{sys.executable} -m po4ncpa_cli.cli inspect {' '.join(TINY)} inspect.screens=1 hydra.run.dir={mnt}/run")
    res = subprocess.run(["unshare", "-rm", "sh", "-c", script], capture_output=True, text=True, timeout=300)
    if "mount" in res.stderr and "permission" in res.stderr.lower():
        pytest.skip("tmpfs mounts are not allowed here")
    assert res.returncode == 1, res.stderr
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "No space left on device" in lines[0], lines
    assert "Traceback" not in res.stdout + res.stderr



def _on_a_small_tmpfs(tmp_path: Path, size: str, body: str) -> subprocess.CompletedProcess:
    """Run the shell ``body`` with a tmpfs of ``size`` mounted at ``$MNT`` (a private mount namespace)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    script = f"set -u; MNT={mnt}; PY={sys.executable}; mount -t tmpfs -o size={size} tmpfs $MNT || exit 99; {body}"
    res = subprocess.run(["unshare", "-rm", "sh", "-c", script], capture_output=True, text=True, timeout=600,
                         cwd=tmp_path)
    if res.returncode == 99:
        pytest.skip("tmpfs mounts are not allowed here")
    return res


def _one_line_full_disk(err: str) -> None:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "No space left on device" in lines[0] and "intact" in lines[0], lines
    assert "Traceback" not in err and "Exception ignored" not in err


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("unshare") is None or os.geteuid() != 0, reason="needs unshare and root for a tmpfs")
@pytest.mark.parametrize("command", ["train", "evaluate"])
def test_disk_filling_during_an_hdf5_write_is_one_line_and_resumes(tmp_path, command):
    """A real 64 KiB tmpfs that fills while the first episode file (HDF5, ~60-200 KiB) is written:
    one line, exit 1, no temporary file, nothing else lost; after the disk grows (remount) the
    same command completes (a training relaunched into its directory; an evaluation again)."""
    if command == "train":
        args = [*SMALL, "train.episodes=4", "train.num_envs=2", "hydra.run.dir=$MNT/run"]
        run = "$PY -m po4ncpa_cli.cli train " + " ".join(a for a in args if not a.startswith("train.run_dir"))
    else:
        from tests.test_evaluate import QUICK, make_dummy_run

        src = make_dummy_run(tmp_path / "src")
        run = (f"mkdir -p $MNT/run/.hydra && cp {src}/.hydra/config.yaml $MNT/run/.hydra/ && "
               f"$PY -m po4ncpa_cli.cli evaluate run=$MNT/run {' '.join(QUICK)} evaluate.report=false")
    body = (f"( {run} ) > out1 2> err1; echo $? > rc1; find $MNT -name '*.tmp-*' > tmp1; "
            f"mount -o remount,size=64m $MNT; ( {run} ) > out2 2> err2; echo $? > rc2; "
            f"find $MNT -name '*.tmp-*' > tmp2; find $MNT -type f > files2")
    res = _on_a_small_tmpfs(tmp_path, "64k", body)
    assert res.returncode == 0, res.stderr
    read = lambda name: (tmp_path / name).read_text()  # noqa: E731
    assert read("rc1").strip() == "1", read("err1")
    _one_line_full_disk(read("err1"))
    assert read("tmp1") == "" and read("tmp2") == ""
    assert read("rc2").strip() == "0", read("err2")[-2000:]
    files = read("files2")
    if command == "train":
        assert "checkpoints/latest.pt" in files and files.count("episodes/train_") >= 2, files
    else:
        assert "summary.json" in files and "episodes_open_loop.h5" in files, files

# --------------------------------------------------------------------------------------------
# The table of docs/bad-inputs.md
# --------------------------------------------------------------------------------------------
BEGIN = "<!-- BEGIN TABLE: generated from tests/test_robustness.py CASES; do not edit by hand -->"
END = "<!-- END TABLE -->"


def render_table() -> str:
    def cell(text: str) -> str:
        return text.replace("|", "\\|")

    def code(text: str) -> str:
        return f"`` {cell(text)} ``" if "`" in text else f"`{cell(text)}`"

    rows = ["| Bad input | Tried | What the user sees | Exit status (CLI) or exception (API) | Test id |", "|---|---|---|---|---|"]
    for c in CASES:
        tried = c.shown or (" ".join(c.args) if c.kind == "api" else "po4ncpa " + " ".join(c.args))
        seen = code(c.sees) if c.sees else "nothing (the command runs; the test checks its files)"
        rows.append(f"| {cell(c.what)} | {code(tried)} | {seen} | {c.exit} | `{c.id}` |")
    return "\n".join([BEGIN, *rows, END])


def test_docs_table_matches_cases():
    text = DOC.read_text()
    assert BEGIN in text and END in text, f"{DOC} lacks the table markers"
    table = text[text.index(BEGIN): text.index(END) + len(END)]
    assert table == render_table(), f"{DOC} is out of date: run .venv/bin/python tests/test_robustness.py"


if __name__ == "__main__":
    text = DOC.read_text()
    start, stop = text.index(BEGIN), text.index(END) + len(END)
    DOC.write_text(text[:start] + render_table() + text[stop:])
    print(render_table())
