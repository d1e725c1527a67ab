"""Resume after a crash (issue 6): SIGKILL mid-run, relaunch, nothing lost or duplicated, and the
resumed run is bit-for-bit the uninterrupted one. ``resume=<run dir>`` and the automatic resume
of a relaunch into the same directory (SLURM requeue)."""

from __future__ import annotations

import csv
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from po4ncpa_cli.io.checkpoint import load_checkpoint
from po4ncpa_cli.config import compose
from po4ncpa_cli.io.storage import read_episodes

from .conftest import tiny_training

#: Tiny and fast (about a second an episode): 48-px pupil, 3 modes, no noise, 5-frame episodes,
#: small networks, one torch thread (so that in-process and subprocess runs are bit-identical).
SMALL = tiny_training(noise=False)
#: Every episode checkpointed and in its own HDF5 file, all kept: the strictest bookkeeping.
EVERY = ["train.checkpoint_every=1", "train.episodes_per_file=1", "train.keep_episode_files=1000"]


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "po4ncpa_cli.cli", "train", *args]


def read_log(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "train_log.csv") as fh:
        return list(csv.DictReader(fh))


def h5_episodes(run_dir: Path) -> list[dict]:
    """Every training episode on disk, in file order; each file must be readable."""
    out = []
    for path in sorted((run_dir / "episodes").glob("*.h5")):
        out += read_episodes(path)[0]
    return out


def checkpoint_episode(run_dir: Path) -> int:
    try:
        return int(load_checkpoint(run_dir / "checkpoints" / "latest.pt")["trainer"]["episode"])
    except Exception:  # absent, or being replaced right now
        return -1


def assert_complete(run_dir: Path, episodes: int) -> None:
    """Every file readable, episodes 0..n-1 exactly once in the HDF5 files and in the log."""
    eps = h5_episodes(run_dir)
    assert [e["episode"] for e in eps] == list(range(episodes)), "HDF5 episodes not consecutive"
    rows = read_log(run_dir)
    assert [int(r["episode"]) for r in rows] == list(range(episodes)), "log has a gap or a duplicate"
    frames = [int(r["frames"]) for r in rows]
    assert frames == [5 * (k + 1) for k in range(episodes)]
    assert checkpoint_episode(run_dir) == episodes
    assert not list(run_dir.rglob("*.tmp-*")), "temporary files left behind"


def comparable(rows: list[dict[str, str]]) -> list[list[str]]:
    """Log columns that are not wall times."""
    cols = ["episode", "frames", "phase", "mean_strehl", "mean_reward", "mean_residual_rms_nm", "dynamics_loss",
            "policy_loss"]
    return [[r[c] for c in cols] for r in rows]


def assert_same_run(a: Path, b: Path) -> None:
    ea, eb = h5_episodes(a), h5_episodes(b)
    assert len(ea) == len(eb)
    for x, y in zip(ea, eb):
        for key in ("images", "dm_coeffs", "ncpa_coeffs", "strehl", "reward"):
            assert x[key].tobytes() == y[key].tobytes(), f"episode {x['episode']}: {key} differs"
    assert comparable(read_log(a)) == comparable(read_log(b))
    wa = load_checkpoint(a / "checkpoints" / "latest.pt")["agent"]
    wb = load_checkpoint(b / "checkpoints" / "latest.pt")["agent"]
    for net in ("policy", "dynamics"):
        for k in wa[net]:
            assert wa[net][k].numpy().tobytes() == wb[net][k].numpy().tobytes(), f"{net}.{k} differs"


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted 6-episode run (in-process)."""
    from po4ncpa_cli.commands.train import run

    root = tmp_path_factory.mktemp("reference")
    return run(compose("train", SMALL + EVERY + ["train.episodes=6", "train.progress=none", f"train.run_dir={root / 'run'}"]))


@pytest.mark.slow
def test_sigkill_mid_run_then_relaunch_resumes_without_loss(tmp_path, reference):
    run_dir = tmp_path / "run"
    args = cli(*SMALL, *EVERY, "train.episodes=6", "train.progress=lines", "train.progress_every=1",
               f"hydra.run.dir={run_dir}")
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.time() + 300
    while checkpoint_episode(run_dir) < 2 and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be killed:\n" + proc.stderr.read()[-2000:]
    time.sleep(0.3)  # somewhere inside the next episode or its writes
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_at = checkpoint_episode(run_dir)
    assert 2 <= killed_at < 6
    # every file on disk after the kill is readable (a file is complete or absent)
    h5_episodes(run_dir)
    # the same command again: an automatic resume, as a SLURM requeue does
    done = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"resuming {run_dir} at episode {killed_at}" in done.stdout + done.stderr
    assert_complete(run_dir, 6)
    assert_same_run(run_dir, reference)
    # the non-interactive progress: one line per episode of the resumed part
    lines = [line for line in (done.stdout + done.stderr).splitlines() if line.startswith("po4ncpa train: episode ")]
    assert [int(line.split()[3]) for line in lines] == list(range(killed_at + 1, 7))


@pytest.mark.slow
def test_resume_option_extends_a_finished_run(tmp_path, reference):
    """``resume=<dir>`` alone continues a run with its own config (its overrides are reused);
    only the budget may change; nothing is created elsewhere."""
    run_dir = tmp_path / "run"
    first = subprocess.run(cli(*SMALL, *EVERY, "train.episodes=3", f"hydra.run.dir={run_dir}"), capture_output=True,
                           text=True, timeout=600, cwd=tmp_path)
    assert first.returncode == 0, first.stderr[-3000:]
    more = subprocess.run(cli(f"resume={run_dir}", "train.episodes=6"), capture_output=True, text=True, timeout=600,
                          cwd=tmp_path)
    assert more.returncode == 0, more.stderr[-3000:]
    assert not (tmp_path / "outputs").exists(), "resume created another run directory"
    assert_complete(run_dir, 6)
    assert_same_run(run_dir, reference)




def run_cli(args: list[str]) -> int:
    """``po4ncpa <args>`` in-process; its exit status."""
    from po4ncpa_cli.cli import main

    argv = sys.argv[:]
    try:
        main(args)
        return 0
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 1
    finally:
        sys.argv = argv


def test_full_disk_then_rerun_resumes_without_loss(tmp_path, reference, monkeypatch, capfd):
    """The disk fills up mid-run (every rename from the 10th on fails with ENOSPC): one line, exit 1,
    every file on disk intact; the same command once space is back finishes the run, bit for bit
    the uninterrupted one."""
    import errno

    run_dir = tmp_path / "run"
    args = ["train", *SMALL, *EVERY, "train.episodes=6", "train.progress=none", f"hydra.run.dir={run_dir}"]
    original, calls = os.replace, []

    def replace(src, dst):
        calls.append(dst)
        if len(calls) > 9:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(dst))
        return original(src, dst)

    monkeypatch.setattr("po4ncpa_cli.io.storage.os.replace", replace)
    assert run_cli(args) == 1
    err = [line for line in capfd.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "No space left on device" in err[0], err
    stopped_at = checkpoint_episode(run_dir)
    assert 1 <= stopped_at < 6
    h5_episodes(run_dir)  # all readable
    monkeypatch.setattr("po4ncpa_cli.io.storage.os.replace", original)
    assert run_cli(args) == 0
    assert f"resuming {run_dir} at episode {stopped_at}" in capfd.readouterr().out
    assert_complete(run_dir, 6)
    assert_same_run(run_dir, reference)


def test_progress_is_a_line_every_n_episodes_off_a_terminal(caplog):
    import logging

    from po4ncpa_cli.commands.train import Progress

    progress = Progress("auto", total=6, initial=0, every=2)  # pytest's stderr is not a terminal
    assert progress.bar is None and progress.mode == "lines"
    with caplog.at_level(logging.INFO, logger="po4ncpa.train"):  # lines go through logging (train.log)
        for k in range(6):
            progress.update(1, {"episode": k, "frames": 5 * (k + 1), "wall_time_s": float(k), "mean_strehl": 0.9,
                                "mean_residual_rms_nm": 300.0, "dynamics_loss": 1.0, "policy_loss": 2.0,
                                "phase": "policy"})
        progress.close()
    lines = [r.getMessage() for r in caplog.records]
    assert [line.split()[3] for line in lines] == ["2", "4", "6"]
    assert all(line.startswith("po4ncpa train: episode ") and "Strehl=0.9000" in line for line in lines)


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("unshare") is None or os.geteuid() != 0, reason="needs unshare and root for a tmpfs")
def test_real_full_disk_then_more_space_resumes(tmp_path, reference):
    """A real full disk: a 3 MiB tmpfs (in a private mount namespace) fills up during the second
    checkpoint. One line, exit 1, every file left readable; after the tmpfs is enlarged the same
    command finishes the run, identical to the uninterrupted one."""
    disk = tmp_path / "disk"
    disk.mkdir()
    cmd = " ".join(shlex.quote(a) for a in cli(*SMALL, *EVERY, "train.episodes=6", "train.progress=none",
                                                  f"hydra.run.dir={disk}/run"))
    t = shlex.quote(str(tmp_path))
    script = (f"mount -t tmpfs -o size=3m tmpfs {disk} || exit 99; "
              f"{cmd} >{t}/first.out 2>{t}/first.err; echo $? >{t}/first.rc; cp -a {disk}/run {t}/after_fail; "
              f"mount -o remount,size=256m {disk} && {cmd} >{t}/second.out 2>&1; echo $? >{t}/second.rc; "
              f"cp -a {disk}/run {t}/final")
    res = subprocess.run(["unshare", "-rm", "sh", "-c", script], capture_output=True, text=True, timeout=900)
    if res.returncode == 99:
        pytest.skip("tmpfs mounts are not allowed here: " + res.stderr.strip()[:200])
    assert (tmp_path / "first.rc").read_text().strip() == "1"
    err = [line for line in (tmp_path / "first.err").read_text().splitlines() if line.strip()]
    assert len(err) == 1 and "No space left on device" in err[0] and "Traceback" not in err[0], err
    failed = tmp_path / "after_fail"
    h5_episodes(failed)  # every episode file readable
    assert checkpoint_episode(failed) >= 1
    assert not list(failed.rglob("*.tmp-*"))
    assert (tmp_path / "second.rc").read_text().strip() == "0", (tmp_path / "second.out").read_text()[-3000:]
    assert_complete(tmp_path / "final", 6)
    assert_same_run(tmp_path / "final", reference)


@pytest.mark.slow  # 36 s each: a training interrupted, then relaunched to the end
@pytest.mark.parametrize("stop", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_ctrl_c_or_sigterm_during_training_is_one_line_130_and_resumes(tmp_path, reference, stop):
    """SIGINT (Ctrl-C) or SIGTERM (a scheduler's preemption; a training used to die without a
    word) in the middle of a training: one line, exit 130, no traceback, no temporary file; the
    same command again resumes and ends as the uninterrupted run."""
    run_dir = tmp_path / "run"
    args = cli(*SMALL, *EVERY, "train.episodes=6", "train.progress=none", f"hydra.run.dir={run_dir}")
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while checkpoint_episode(run_dir) < 2 and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be interrupted:\n" + proc.stderr.read()[-2000:]
    proc.send_signal(stop)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-3000:]
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("po4ncpa: error: interrupted") and "resume" in lines[0], lines
    assert not list(run_dir.rglob("*.tmp-*")), "temporary files left behind"
    done = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert_complete(run_dir, 6)
    assert_same_run(run_dir, reference)


@pytest.mark.slow
def test_two_launches_at_one_directory_leave_the_first_run_intact(tmp_path):
    """Two trainings with different configs started at one directory half a second apart: one
    runs, the other is refused with one line before it writes anything there; the directory's
    recorded config, checkpoint, resume and evaluation are all the running one's."""
    import json

    import yaml

    run_dir = tmp_path / "run"
    launches = {cor: cli(*SMALL, "train.episodes=4", "train.progress=none", f"coronagraph={cor}", f"seed={seed}",
                         f"hydra.run.dir={run_dir}") for cor, seed in (("svc", 0), ("vvc", 1))}
    procs = {}
    for cor, args in launches.items():
        procs[cor] = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(0.5)
    results = {cor: (p.wait(timeout=600), p.stderr.read()) for cor, p in procs.items()}
    winners = [cor for cor, (code, _) in results.items() if code == 0]
    assert len(winners) == 1, results
    winner = winners[0]
    code, err = next(r for cor, r in results.items() if cor != winner)
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1, (code, lines)
    assert "in use by another po4ncpa train" in lines[0] or "holds a run trained with" in lines[0], lines
    saved = yaml.safe_load((run_dir / ".hydra" / "config.yaml").read_text())
    assert saved["coronagraph"]["type"] == winner and saved["seed"] == (0 if winner == "svc" else 1)
    assert yaml.safe_load(load_checkpoint(run_dir / "checkpoints" / "latest.pt")["config_yaml"])["coronagraph"]["type"] == winner
    resumed = subprocess.run(cli(f"resume={run_dir}", "train.episodes=5"), capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    evaluated = subprocess.run([sys.executable, "-m", "po4ncpa_cli.cli", "evaluate", f"run={run_dir}",
                                "eval.static.episodes=1", "eval.static.steps=4", "eval.static.discard=1",
                                "evaluate.report=false", "evaluate.engine=hcipy"], capture_output=True, text=True, timeout=600)
    assert evaluated.returncode == 0, evaluated.stderr[-2000:]
    (summary,) = [json.loads(p.read_text()) for p in (run_dir / "eval").glob("*/summary.json")]
    assert summary["coronagraph"] == winner


def recorded_run(run: Path, overrides_yaml: str, config_yaml: str) -> Path:
    """A run directory holding only Hydra's record (``overrides.yaml``, ``config.yaml``) and an
    empty ``latest.pt``: what :func:`expand_resume` reads."""
    (run / ".hydra").mkdir(parents=True)
    (run / "checkpoints").mkdir()
    (run / "checkpoints" / "latest.pt").write_bytes(b"")
    (run / ".hydra" / "overrides.yaml").write_text(overrides_yaml)
    (run / ".hydra" / "config.yaml").write_text(config_yaml)
    return run


def test_resume_pins_the_runs_own_value_of_a_default_that_moved(tmp_path):
    """A run recorded with sim.engine=hcipy (the training default before 2026-12-17) resumes on
    hcipy, not on today's torch default; a sim.engine given on the command line still wins."""
    from po4ncpa_cli.io.resume import expand_resume

    run = recorded_run(tmp_path / "old", "- coronagraph=vvc\n", "sim:\n  engine: hcipy\n")
    args = [f"resume={run}"]
    assert "sim.engine=hcipy" in expand_resume(args, args, False)
    args = [f"resume={run}", "sim.engine=torch"]
    out = expand_resume(args, args, False)
    assert "sim.engine=torch" in out and "sim.engine=hcipy" not in out


def test_resume_pins_the_runs_own_agent_where_the_default_agent_moved(tmp_path):
    """A run recorded before the optical-model agent became the default (2026-12-21) without an
    ``agent=`` of its own resumes with the agent Hydra recorded for it (``.hydra/hydra.yaml``),
    or without that record the one its config's ``agent.dynamics`` names; an ``agent=`` in the
    run's overrides or on the command line wins."""
    from po4ncpa_cli.io.resume import expand_resume

    run = recorded_run(tmp_path / "old", "- experiment=paper_svc_static\n", "agent:\n  dynamics: cnn\n")
    (run / ".hydra" / "hydra.yaml").write_text("hydra:\n  runtime:\n    choices:\n      agent: po4ncpa_svc\n"
                                                "      experiment: paper_svc_static\n")
    args = [f"resume={run}"]
    assert "agent=po4ncpa_svc" in expand_resume(args, args, False)
    (run / ".hydra" / "hydra.yaml").unlink()
    assert "agent=po4ncpa" in expand_resume(args, args, False)
    (run / ".hydra" / "config.yaml").write_text("agent:\n  dynamics: optical\n")
    assert "agent=po4ncpa_optical" in expand_resume(args, args, False)
    args = [f"resume={run}", "agent=po4ncpa_paper"]
    assert [a for a in expand_resume(args, args, False) if a.startswith("agent=")] == ["agent=po4ncpa_paper"]
    (run / ".hydra" / "overrides.yaml").write_text("- agent=po4ncpa_smoke\n")
    args = [f"resume={run}"]
    assert [a for a in expand_resume(args, args, False) if a.startswith("agent=")] == ["agent=po4ncpa_smoke"]


def test_resume_applies_only_the_site_config_named_on_its_own_command_line(tmp_path):
    """A run's recorded ``local=<name>`` (and Hydra's settings) are not replayed by ``resume=``: a
    received run cannot pull in a site config, with its Hydra callbacks, from the working directory."""
    from po4ncpa_cli.io.resume import expand_resume

    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / "checkpoints").mkdir()
    (run / "checkpoints" / "latest.pt").write_bytes(b"")
    (run / ".hydra" / "overrides.yaml").write_text("- coronagraph=vvc\n- local=evil\n- +hydra.callbacks.x._target_=os.getcwd\n")
    args = [f"resume={run}"]
    out = expand_resume(args, args, False)
    assert "coronagraph=vvc" in out and not any("local" in o or "callbacks" in o for o in out), out
    args = [f"resume={run}", "local=slurm"]
    assert "local=slurm" in expand_resume(args, args, False)


def test_a_schedulers_log_in_a_new_run_directory_does_not_make_it_someone_elses(tmp_path):
    """``#SBATCH --output=<run>/slurm-%j.out`` with a fixed ``hydra.run.dir=<run>``: SLURM writes
    its log into the folder before the job starts; the folder is still the training's to claim.
    A file of anyone else's there still refuses it, before anything is written."""
    from po4ncpa_cli.errors import UserError
    from po4ncpa_cli.io.run_dir import MARKER, check_claimable, claim

    run = tmp_path / "run"
    run.mkdir()
    (run / "slurm-123456.out").write_text("job started\n")
    claim(run, hydra_started=False)
    assert (run / MARKER).is_file()
    theirs = tmp_path / "theirs"
    theirs.mkdir()
    (theirs / "slurm-7.out").write_text("")
    (theirs / "notes.txt").write_text("theirs")
    with pytest.raises(UserError, match=r"holds files po4ncpa train did not write \(notes.txt\)"):
        check_claimable(theirs, hydra_started=False)
    assert sorted(p.name for p in theirs.iterdir()) == ["notes.txt", "slurm-7.out"]
