"""Scale-out through Hydra launchers (issue 6): joblib, submitit's local executor, site configs.

Every sweep runs the real console script on tiny configs and checks one output directory per
job, named after the job's overrides (``conf/system.yaml``: ``hydra.sweep.subdir``), holding that
job's own resolved config and outputs.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples" / "local"
INSPECT_PNGS = {"pupil.png", "lyot_stop.png", "psf_images.png", "raw_contrast.png"}


def po4ncpa(*args, cwd, env=None, timeout=300):
    full_env = dict(os.environ, **(env or {}))
    return subprocess.run([sys.executable, "-m", "po4ncpa_cli.cli", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=timeout, env=full_env)


def job_dirs(sweep: Path) -> dict[str, Path]:
    """Job directories of a sweep (Hydra's and submitit's own entries left out)."""
    return {p.name: p for p in sweep.iterdir() if p.is_dir() and not p.name.startswith(".")}


def assert_one_dir_per_job(sweep: Path, expected: dict[str, str]) -> None:
    """``expected``: job directory name -> coronagraph.type its config must hold."""
    dirs = job_dirs(sweep)
    assert sorted(dirs) == sorted(expected), f"job directories {sorted(dirs)}"
    for name, coronagraph in expected.items():
        cfg = yaml.safe_load((dirs[name] / ".hydra" / "config.yaml").read_text())
        assert cfg["coronagraph"]["type"] == coronagraph
        assert cfg["telescope"]["pupil_pixels"] == 48 and cfg["inspect"]["screens"] == 2
        assert INSPECT_PNGS <= {p.name for p in dirs[name].glob("*.png")}, f"{name}: figures missing"


SWEEP = ["-m", "telescope=tiny", "inspect.screens=2", "coronagraph=svc,vvc"]
EXPECTED = {"coronagraph=svc,inspect.screens=2,telescope=tiny": "svc",
            "coronagraph=vvc,inspect.screens=2,telescope=tiny": "vvc"}


@pytest.fixture
def site(tmp_path):
    """A working directory holding a copy of ``examples/local`` as ``conf/local``."""
    shutil.copytree(EXAMPLES, tmp_path / "conf" / "local", ignore=shutil.ignore_patterns("*.md"))
    return tmp_path


@pytest.mark.slow  # 15-22 s; the fast suite keeps a joblib sweep (case sweep-job-fails-joblib) and the site-config tests
def test_joblib_sweep_through_site_config(site):
    """``local=workstation`` (examples/local/workstation.yaml) runs the jobs with joblib, in
    parallel processes; ``local`` itself is not part of the directory names."""
    sweep = site / "sweep"
    res = po4ncpa("inspect", *SWEEP, "local=workstation", f"hydra.sweep.dir={sweep}", cwd=site)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "Joblib.Parallel" in res.stdout + res.stderr, "the joblib launcher did not run the sweep"
    assert_one_dir_per_job(sweep, EXPECTED)
    hydra_cfg = yaml.safe_load((sweep / next(iter(EXPECTED)) / ".hydra" / "hydra.yaml").read_text())
    assert hydra_cfg["hydra"]["runtime"]["choices"]["hydra/launcher"] == "joblib"


@pytest.mark.slow
def test_submitit_local_sweep(tmp_path):
    """``hydra/launcher=submitit_local``: the submitit code path SLURM uses, on this machine."""
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    sweep = tmp_path / "sweep"
    res = po4ncpa("inspect", *SWEEP, "hydra/launcher=submitit_local", f"hydra.sweep.dir={sweep}", cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    assert_one_dir_per_job(sweep, EXPECTED)
    logs = list((sweep / ".submitit").rglob("*_log.out"))
    assert len(logs) == 2, "one submitit job per sweep job"


def test_slurm_site_config_composes(site):
    """The committed SLURM example selects submitit's SLURM launcher with its placeholders."""
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    res = po4ncpa("inspect", "--cfg", "hydra", "local=slurm", cwd=site)
    assert res.returncode == 0, res.stderr
    launcher = yaml.safe_load(res.stdout)["hydra"]["launcher"]
    assert launcher["_target_"].endswith("submitit_launcher.SlurmLauncher")
    assert launcher["partition"] == "<PARTITION>" and launcher["gpus_per_node"] == 1
    assert launcher["max_num_timeout"] >= 1


@pytest.mark.slow  # 18 s; test_compose_finds_site_configs and test_slurm_site_config_composes stay fast
def test_site_default_applies_only_when_asked(tmp_path):
    """``local/default.yaml`` applies from ``$PO4NCPA_CONF_DIR`` without any override, and from the
    working directory's ``conf/`` only when named (``local=default``): a folder the user did not
    make never changes a command by being the working directory (one note line says it is not applied)."""
    site = tmp_path / "site"
    (site / "local").mkdir(parents=True)
    (site / "local" / "default.yaml").write_text("# @package _global_\nseed: 7\n")
    in_cwd_default = "# @package _global_\nseed: 5\n"
    plain = po4ncpa("inspect", "--cfg", "job", cwd=tmp_path)
    assert yaml.safe_load(plain.stdout)["seed"] == 0
    by_env = po4ncpa("inspect", "--cfg", "job", cwd=tmp_path, env={"PO4NCPA_CONF_DIR": str(site)})
    assert by_env.returncode == 0, by_env.stderr
    assert yaml.safe_load(by_env.stdout)["seed"] == 7
    (tmp_path / "conf" / "local").mkdir(parents=True)
    (tmp_path / "conf" / "local" / "default.yaml").write_text(in_cwd_default)
    in_cwd = po4ncpa("inspect", "--cfg", "job", cwd=tmp_path)
    assert yaml.safe_load(in_cwd.stdout)["seed"] == 0
    assert in_cwd.stderr.strip() == (f"po4ncpa: note: {tmp_path.resolve()}/conf/local/default.yaml is not applied (a site "
                                     "config applies when named, local=default, or from $PO4NCPA_CONF_DIR/local/)")
    named = po4ncpa("inspect", "--cfg", "job", "local=default", cwd=tmp_path)
    assert yaml.safe_load(named.stdout)["seed"] == 5 and named.stderr == ""
    # with the variable set, its default applies and the working directory's is not even searched
    both = po4ncpa("inspect", "--cfg", "job", cwd=tmp_path, env={"PO4NCPA_CONF_DIR": str(site)})
    assert yaml.safe_load(both.stdout)["seed"] == 7 and both.stderr == ""
    # a command-line value still wins over the site default
    explicit = po4ncpa("inspect", "--cfg", "job", "seed=3", cwd=tmp_path, env={"PO4NCPA_CONF_DIR": str(site)})
    assert yaml.safe_load(explicit.stdout)["seed"] == 3


def test_site_default_of_the_variable_leaves_report_and_analyze_alone(tmp_path, monkeypatch):
    """``$PO4NCPA_CONF_DIR/local/default.yaml`` applies to the configs that take site configs (those
    with ``system.yaml`` in their defaults, :data:`SITE_CONFIG_USERS`) and not to report and
    analyze, which read files (a ``local=`` there is one line)."""
    from po4ncpa_cli.config import ConfigError
    from po4ncpa_cli.config.compose import SITE_CONFIG_USERS, compose

    conf = REPO / "conf"
    users = {p.stem for p in conf.glob("*.yaml")
             if p.stem == "system" or "system" in (yaml.safe_load(p.read_text()).get("defaults") or [])}
    assert users == set(SITE_CONFIG_USERS)
    (tmp_path / "local").mkdir()
    (tmp_path / "local" / "default.yaml").write_text("# @package _global_\nseed: 7\ntrain: {torch_threads: 1}\n")
    monkeypatch.setenv("PO4NCPA_CONF_DIR", str(tmp_path))
    assert compose("inspect").seed == 7 and compose("train").seed == 7  # train.* there is no unknown key for inspect
    assert compose("report", ["run=x"]).run == "x" and compose("analyze", ["run=x"]).run == "x"
    with pytest.raises(ConfigError, match="^local=default: po4ncpa report takes no site config"):
        compose("report", ["run=x", "local=default"])


def test_compose_finds_site_configs(site, monkeypatch):
    """The compose API (what tests and scripts use) sees the same site configs as the CLI."""
    from po4ncpa_cli.config.compose import compose, local_config_dirs, local_options

    monkeypatch.chdir(site)
    assert {"default", "slurm", "workstation"} <= set(local_options(local_config_dirs(["local=slurm"])))
    cfg = compose("inspect", ["local=workstation"], return_hydra_config=True)
    assert cfg.hydra.launcher.n_jobs == 2


def test_experiment_sets_the_training_budget():
    """An experiment config overrides train.yaml's own values (its budget takes effect)."""
    from po4ncpa_cli.config import compose

    own = yaml.safe_load((REPO / "conf" / "experiment" / "paper_svc_static.yaml").read_text())["train"]
    cfg = compose("train", ["experiment=paper_svc_static"])
    assert {k: cfg.train[k] for k in own} == own
    assert own["episodes"] != compose("train").train.episodes, "pick an experiment whose budget differs"
    assert compose("train", ["experiment=paper_svc_static", "train.episodes=3"]).train.episodes == 3


#: A tiny training as an experiment file, so that the job directories are named after the sweep.
TINY_EXPERIMENT = """# @package _global_
defaults:
  - override /telescope: tiny
  - override /agent: po4ncpa
dm: {n_modes: 3}
camera: {noise: false}
sim: {episode_steps: 5, engine: hcipy}
agent:
  network: {channels: [4], strides: [2], hidden: 16}
  ensemble_size: 2
  minibatch: 8
  action_scale_screens: 4
  warmup_episodes: 1
  dynamics_iters: 2
  policy_iters: 1
train: {episodes: 2, num_envs: 1, best_window: 1, torch_threads: 1, progress: lines, progress_every: 1}
"""


@pytest.mark.slow
@pytest.mark.parametrize("launcher", ["joblib", "submitit_local"])
def test_train_sweep(tmp_path, launcher):
    """``po4ncpa train -m seed=0,1 coronagraph=svc,vvc``: four trainings, one directory each, named
    after its overrides, each a complete run (the experiment file comes from ``$PO4NCPA_CONF_DIR``)."""
    from po4ncpa_cli.io.checkpoint import load_checkpoint
    from po4ncpa_cli.io.storage import read_episodes

    (tmp_path / "conf" / "local").mkdir(parents=True)
    (tmp_path / "conf" / "experiment").mkdir()
    (tmp_path / "conf" / "experiment" / "tiny_sweep.yaml").write_text(TINY_EXPERIMENT)
    sweep = tmp_path / "sweep"
    conf = {"PO4NCPA_CONF_DIR": str(tmp_path / "conf")}
    res = po4ncpa("train", "-m", "seed=0,1", "coronagraph=svc,vvc", "experiment=tiny_sweep", f"hydra/launcher={launcher}",
                  f"hydra.sweep.dir={sweep}", cwd=tmp_path, timeout=1500, env=conf)
    assert res.returncode == 0, res.stderr[-3000:]
    dirs = job_dirs(sweep)
    assert sorted(dirs) == sorted(f"coronagraph={c},experiment=tiny_sweep,seed={s}" for c in ("svc", "vvc") for s in (0, 1))
    for name, run in dirs.items():
        cfg = yaml.safe_load((run / ".hydra" / "config.yaml").read_text())
        assert f"coronagraph={cfg['coronagraph']['type']}" in name and f"seed={cfg['seed']}" in name
        assert cfg["telescope"]["pupil_pixels"] == 48 and cfg["train"]["episodes"] == 2
        assert load_checkpoint(run / "checkpoints" / "latest.pt")["trainer"]["episode"] == 2
        assert [e["episode"] for f in sorted((run / "episodes").glob("*.h5")) for e in read_episodes(f)[0]] == [0, 1]
    if launcher == "submitit_local":
        # The same sweep again into the same directories (a requeued or restarted sweep): every job
        # resumes its run and, its budget being spent, ends at once without a new episode.
        again = po4ncpa("train", "-m", "seed=0,1", "coronagraph=svc,vvc", "experiment=tiny_sweep",
                        f"hydra/launcher={launcher}", f"hydra.sweep.dir={sweep}", cwd=tmp_path, timeout=1500, env=conf)
        assert again.returncode == 0, again.stderr[-3000:]
        logs = "".join(p.read_text() for p in (sweep / ".submitit").rglob("*_log.out"))
        assert logs.count("resuming ") == 4 and logs.count("at episode 2 of 2") == 4
        for run in dirs.values():
            assert load_checkpoint(run / "checkpoints" / "latest.pt")["trainer"]["episode"] == 2
