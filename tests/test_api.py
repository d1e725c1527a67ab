"""The Python API (po4ncpa_cli.api): the CLI's composition and jobs from Python, results as arrays."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from omegaconf import OmegaConf

from po4ncpa_cli import api
from po4ncpa_cli.config import compose
from po4ncpa_cli.errors import ConfigError, UserError
from po4ncpa_cli.io.files import StorageError
from po4ncpa_cli.metrics import FIRST_KEPT_FRAME, NM, modal_errors, modal_statistics

from .conftest import tiny_training

REPO = Path(__file__).resolve().parents[1]
NOTEBOOK = REPO / "examples" / "quickstart.ipynb"
#: A two-episode training of tiny_training's size and a short evaluation of three controllers.
TRAIN = tiny_training(False, "train.episodes=2", "train.validate_every=0", "train.episodes_per_file=2")
EVAL = ("eval.static.episodes=2", "eval.static.steps=6", "evaluate.controllers=[agent,open_loop,fitting]",
        "evaluate.engine=hcipy", "evaluate.report=false")


# --------------------------------------------------------------------------------------------
# compose
# --------------------------------------------------------------------------------------------
def test_compose_is_the_clis_composition_with_the_subcommands_checks():
    cfg = api.compose("experiment=smoke", "coronagraph=vvc")
    assert OmegaConf.to_yaml(cfg) == OmegaConf.to_yaml(compose("train", ["experiment=smoke", "coronagraph=vvc"]))
    assert (cfg.telescope.name, cfg.coronagraph.type, cfg.train.episodes) == ("tiny", "vvc", 6)
    with pytest.raises(ConfigError, match=r"^coronagraph=foo is not an option; choose one of: none, svc, vvc$"):
        api.compose("coronagraph=foo")
    # a row of the evaluate subcommand's own checks (not among the common ones), as the CLI checks it
    with pytest.raises(ConfigError, match=r"eval\.static\.steps=1 is not allowed"):
        api.compose("run=x", "eval.static.steps=1", subcommand="evaluate")
    with pytest.raises(UserError, match="subcommand='evaluat' is not one of: train, evaluate"):
        api.compose(subcommand="evaluat")


def test_smoke_experiment_reaches_the_evaluation_protocol():
    """experiment=smoke on an evaluation gives its short protocol (the run's system is untouched)."""
    cfg = api.compose("run=x", "experiment=smoke", subcommand="evaluate")
    assert (cfg.eval.static.episodes, cfg.eval.static.steps, cfg.eval.dynamic.steps) == (4, 12, 60)
    assert api.compose("run=x", subcommand="evaluate").eval.static.episodes == 50  # eval=quick otherwise


@pytest.mark.parametrize("agent", ["phase_diversity", "po4ncpa_optical"])
def test_another_agent_replaces_the_smoke_experiments_whole(agent):
    """experiment=smoke's small PO4NCPA is a group choice (agent=po4ncpa_smoke): agent=<another>
    on the command line gets that agent's own settings, none of smoke's (phase diversity was
    refused: 'agent.warmup_episodes is not a setting of agent=phase_diversity')."""
    cfg = api.compose("run=none", "experiment=smoke", f"agent={agent}", subcommand="evaluate")
    assert cfg.agent == api.compose("run=none", f"agent={agent}", subcommand="evaluate").agent
    assert api.compose("experiment=smoke").agent.warmup_episodes == 2


# --------------------------------------------------------------------------------------------
# train, evaluate, report, load
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    """A tiny training through the API, evaluated through the API: (run dir, eval dir)."""
    root = tmp_path_factory.mktemp("api")
    run = api.train(*TRAIN, run_dir=root / "run")
    return run, api.evaluate(run, *EVAL)


def test_train_writes_a_run_as_the_console_script_does(evaluated):
    run, _ = evaluated
    assert (run / "checkpoints" / "latest.pt").is_file() and (run / "train_log.csv").is_file()
    # Hydra's two records of a console-script run: the job's config and its overrides (Hydra's own,
    # hydra.run.dir=..., are not the job's)
    recorded = (run / ".hydra" / "config.yaml").read_text()
    assert recorded == OmegaConf.to_yaml(compose("train", TRAIN + [f"hydra.run.dir={run}"]))
    assert yaml.safe_load((run / ".hydra" / "overrides.yaml").read_text()) == TRAIN
    assert len((run / "train_log.csv").read_text().splitlines()) == 1 + 2


def test_a_run_trained_from_python_resumes_from_its_records(evaluated, tmp_path):
    """resume=<run> composes the run's own overrides from .hydra/overrides.yaml (a copy of the run)."""
    import shutil

    run = tmp_path / "copy"
    shutil.copytree(evaluated[0], run, ignore=shutil.ignore_patterns("eval", "train.lock"))
    assert api.train(f"resume={run}", "train.episodes=3") == run.absolute()
    rows = (run / "train_log.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["0", "1", "2"]


def test_train_refuses_a_directory_that_holds_another_run(evaluated):
    run, _ = evaluated
    with pytest.raises((ConfigError, UserError), match="coronagraph"):
        api.train(*TRAIN, "coronagraph=vvc", run_dir=run)


def test_load_summary_and_episodes_agree_with_the_evaluation(evaluated):
    run, eval_dir = evaluated
    summary = api.load_summary(eval_dir)
    assert summary == api.load_summary(eval_dir / "summary.json") == api.load_summary(run)  # latest evaluation
    assert set(summary["controllers"]) == {"po4ncpa", "open_loop", "fitting"}
    ep = api.load_episodes(eval_dir, "open_loop")
    assert ep.controller == "open_loop" and ep.path == eval_dir / "episodes_open_loop.h5"
    assert ep.episode.tolist() == [100000, 100001] and len(ep) == 2
    assert ep["images"].shape == (2, 6, 33, 33) and ep["images"].dtype == np.float32
    assert ep["dm_coeffs"].shape == ep["ncpa_coeffs"].shape == (2, 6, 3)
    assert ep["actions"].shape == (2, 5, 3) and ep["strehl"].shape == (2, 6)
    assert ep["mean_image_noiseless"].shape == (2, 33, 33)
    assert (ep.units["dm_coeffs"], ep.units["time"], ep.units["strehl"]) == ("m", "s", "1")
    assert ep.system["noll_indices"].tolist() == summary["noll_indices"] == [2, 3, 4]
    assert ep.system["separation_lambda_d"].shape == (33, 33)
    assert ep.protocol["discard"] == FIRST_KEPT_FRAME and ep.protocol["steps"] == 6
    # the arrays give back the summary's figures
    for name, c in summary["controllers"].items():
        e = api.load_episodes(eval_dir, name, datasets=["ncpa_coeffs", "dm_coeffs"])
        assert "images" not in e.data
        rms = modal_statistics(modal_errors(e["ncpa_coeffs"], e["dm_coeffs"]), e.protocol["discard"])["rms"]
        np.testing.assert_allclose(rms * NM, c["modal_rms_nm"], rtol=1e-12)
    assert api.load_episodes(eval_dir).controller == summary["agent"] == "po4ncpa"  # default: the agent
    # a training's episode file too
    train_ep = api.load_episodes(next((run / "episodes").glob("train_*.h5")))
    assert train_ep.protocol is None and train_ep["images"].shape == (2, 6, 33, 33)


def test_load_errors_are_one_line(evaluated, tmp_path):
    run, eval_dir = evaluated
    with pytest.raises(UserError, match=r"controller=phase_diversity was not evaluated in .*; choose one of: "
                                        r"fitting, open_loop, po4ncpa$"):
        api.load_episodes(eval_dir, "phase_diversity")
    (tmp_path / "x.h5").write_bytes(b"not hdf5")
    with pytest.raises(StorageError, match="x.h5: unreadable or corrupt HDF5 file"):
        api.load_episodes(tmp_path / "x.h5")
    with pytest.raises(UserError, match="no summary.json, and no evaluation under"):
        api.load_summary(tmp_path)
    with pytest.raises(UserError, match="no such file or directory"):
        api.load_summary(tmp_path / "absent")


def test_load_summary_of_latest_is_the_newest_evaluation_under_outputs(evaluated, tmp_path, monkeypatch):
    """``"latest"`` as ``run=latest``: the newest evaluation under ./outputs; none there, one line."""
    import shutil

    _, eval_dir = evaluated
    monkeypatch.chdir(tmp_path)
    with pytest.raises(UserError, match=r"run=latest: no evaluation under .*outputs \(no summary.json found\)"):
        api.load_summary("latest")
    shutil.copytree(eval_dir, tmp_path / "outputs" / "copy")
    assert api.load_summary("latest") == api.load_summary(eval_dir)


def test_evaluation_config_is_the_runs_own_system(evaluated):
    run, eval_dir = evaluated
    cfg = api.evaluation_config(run, *EVAL)
    assert (cfg.telescope.name, cfg.dm.n_modes, cfg.run) == ("tiny", 3, str(run.resolve()))
    assert OmegaConf.to_container(cfg) == json.loads((eval_dir / "summary.json").read_text())["config"]


def test_report_writes_the_evaluations_report(evaluated):
    _, eval_dir = evaluated
    assert not (eval_dir / "report.md").exists()  # evaluate.report=false
    assert api.report(eval_dir) == [eval_dir / "report.md"]
    strehl = api.load_summary(eval_dir)["controllers"]["open_loop"]["strehl_percent"]
    assert f"| open loop | {strehl:.2f} |" in (eval_dir / "report.md").read_text()
    assert (eval_dir / "modal_rms.png").is_file()
    with pytest.raises(UserError, match=r"report\.formats=\['svg'\] is not allowed"):
        api.report(eval_dir, formats=("svg",))


# --------------------------------------------------------------------------------------------
# A fresh process, and the notebook
# --------------------------------------------------------------------------------------------
SMOKE = ("from po4ncpa_cli import api; run = api.train('experiment=smoke'); "
         "summary = api.load_summary(api.evaluate(run, 'experiment=smoke')); "
         "print('SMOKE', summary['protocol']['episodes'], summary['protocol']['steps'], "
         "summary['config']['telescope']['name'], ','.join(summary['controllers']))")


@pytest.mark.slow
def test_python_c_trains_the_smoke_experiment_evaluates_and_loads_the_summary(tmp_path):
    """The issue's check: ``python -c`` with the API trains experiment=smoke, evaluates, loads the summary."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-c", SMOKE], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("SMOKE "))
    protocol, controllers = line.rsplit(" ", 1)
    assert protocol == "SMOKE 4 12 tiny"
    assert set(controllers.split(",")) == {"po4ncpa", "phase_diversity", "open_loop", "fitting", "fitting_delay"}
    runs = list((tmp_path / "outputs" / "train" / "svc_static").iterdir())
    assert len(runs) == 1 and list(runs[0].glob("eval/*/report.md"))


def test_drawing_figures_keeps_the_callers_matplotlib_backend():
    """A report drawn from Python (a notebook's inline backend) does not switch pyplot to Agg."""
    code = ("import matplotlib.pyplot as plt; plt.switch_backend('svg'); "
            "from po4ncpa_cli.report.figures import _plt; _plt(); import matplotlib; print(matplotlib.get_backend())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "svg", out.stderr[-500:]


def test_the_notebook_is_stored_without_outputs():
    nb = json.loads(NOTEBOOK.read_text())
    code = [c for c in nb["cells"] if c["cell_type"] == "code"]
    assert code and all(not c["outputs"] and c["execution_count"] is None for c in code)
    assert any("api.train(" in "".join(c["source"]) for c in code)


@pytest.mark.slow
def test_the_notebook_runs_top_to_bottom(tmp_path):
    nbformat = pytest.importorskip("nbformat", reason="nbformat is in the dev extra: pip install -e '.[dev]'")
    nbclient = pytest.importorskip("nbclient", reason="nbclient is in the dev extra: pip install -e '.[dev]'")
    kernelspec = pytest.importorskip("jupyter_client.kernelspec")

    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    with contextlib.ExitStack() as stack:
        try:
            stack.enter_context(client.setup_kernel())
        except (ImportError, ModuleNotFoundError, kernelspec.NoSuchKernel) as exc:
            pytest.skip(f"no Jupyter kernel here: {type(exc).__name__}: {exc}")  # anything else fails
        for index, cell in enumerate(nb.cells):
            client.execute_cell(cell, index)  # a failing cell raises nbclient's CellExecutionError
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if "image/png" in o.get("data", {})]
    assert len(images) == 3  # contrast curve, modal RMS, mean image
    assert list((tmp_path / "outputs" / "train" / "svc_static").glob("*/eval/*/summary.json"))


def test_the_evaluated_controller_of_a_run_none_evaluation_is_its_first_in_the_evaluations_order():
    """``run=none``: the agent was not evaluated, so the evaluation is about its first controller in
    the order it ran them (``controller_order``: phase diversity), not the alphabetical first key of
    ``summary.json``'s sorted mapping (``fitting``)."""
    from po4ncpa_cli.io.summary import primary_controller

    order = ["phase_diversity", "open_loop", "fitting", "fitting_delay"]
    summary = {"agent": "po4ncpa", "controller_order": order, "controllers": {name: {} for name in sorted(order)}}
    assert primary_controller(summary) == "phase_diversity"
    assert primary_controller(summary | {"agent": "fitting"}) == "fitting"  # an evaluated agent is the one
