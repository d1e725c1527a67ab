"""``po4ncpa report``: figures and report.md from a tiny evaluation, index.md over several runs,
the paper's numbers as typed in (issue 4)."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from po4ncpa_cli.commands import evaluate as ev
from po4ncpa_cli.commands import report as rp
from po4ncpa_cli.report import markdown as md
from po4ncpa_cli.report.figures import FIGURES
from po4ncpa_cli.report.paper import PAPER
from po4ncpa_cli.config import compose
from tests.test_evaluate import QUICK, make_dummy_run

PAPER_TEX = Path(__file__).resolve().parents[2] / "shared" / "paper" / "taskin2026_spie_po4ncpa_vortex.tex"


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """Two evaluated dummy runs under one root: SVC static (with a training CSV) and VVC dynamic."""
    root = tmp_path_factory.mktemp("runs")
    svc = make_dummy_run(root / "svc_static", agent="fitting_delay")
    (svc / "train_log.csv").write_text("episode,frames,mean_reward,mean_strehl,dynamics_loss,wall_time_s\n"
                                       "0,20,-3.0,0.9,1.0,30\n1,40,-2.0,0.95,0.5,60\n2,60,-1.5,0.97,0.2,90\n")
    vvc = make_dummy_run(root / "vvc_dynamic", "coronagraph=vvc", "ncpa=dynamic", agent="fitting_delay")
    out = {}
    for run in (svc, vvc):
        eval_dir, summary = ev.evaluate_run(run, [*QUICK, "evaluate.report=false"], log=lambda *a: None)
        out[run.parent.name] = (run, eval_dir, summary)
    return root, out


def test_report_cfg_job_prints_each_reported_evaluations_config(tiny_runs):
    """``po4ncpa report run=<target> --cfg job``: the config of each evaluation the report would
    read (its own coronagraph and NCPA, not the defaults), with the report's keys; writes nothing."""
    from tests.test_cli import po4ncpa

    root, runs = tiny_runs
    _, vvc_eval, _ = runs["vvc_dynamic"]
    res = po4ncpa("report", f"run={vvc_eval}", "report.formats=[png,pdf]", "--cfg", "job")
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith(f"# the evaluation {vvc_eval}\n")
    assert "type: vvc" in res.stdout and "mode: dynamic" in res.stdout and "- pdf" in res.stdout
    assert not (vvc_eval / "report.md").exists()
    every = po4ncpa("report", f"run={root}", "--cfg", "job")  # a directory of runs: one document each
    assert every.returncode == 0 and every.stdout.count("# the evaluation ") == 2, every.stderr
    assert "type: svc" in every.stdout.split("\n---\n")[0] and "type: vvc" in every.stdout.split("\n---\n")[1]
    missing = po4ncpa("report", f"run={root / 'nowhere'}", "--cfg", "job")
    assert missing.returncode == 2
    assert missing.stderr.strip() == f"po4ncpa: error: run={root / 'nowhere'}: no such directory"


def _links(markdown: str) -> list[str]:
    return re.findall(r"\]\(([^)]+)\)", markdown)


def test_report_renders_figures_and_table_from_a_tiny_run(tiny_runs):
    _, runs = tiny_runs
    run, eval_dir, summary = runs["svc_static"]
    (path,) = md.report_path(run)  # a train run directory: its latest evaluation
    assert path == eval_dir / "report.md"
    text = path.read_text()
    for fig in FIGURES:  # the training curve too: the run has a CSV log
        if fig == "time_series.png":  # dynamic runs only
            assert not (eval_dir / fig).exists() and fig not in text
            continue
        assert (eval_dir / fig).stat().st_size > 5000, fig
        assert f"]({fig})" in text
    for link in _links(text):
        assert (eval_dir / link).is_file(), link  # relative links that resolve
    # The table: this run's Strehl and RMSE beside the paper's (SVC static: fitting 99.74 %).
    fd = summary["controllers"]["fitting_delay"]
    row = next(line for line in text.splitlines() if line.startswith("| fitting + delay |"))
    assert f"{fd['strehl_percent']:.2f}" in row
    row = next(line for line in text.splitlines() if line.startswith("| fitting |"))
    assert "| 99.74 |" in row
    row = next(line for line in text.splitlines() if line.startswith("| open loop |"))
    assert "| 98.85 |" in row
    assert "266 ± 9 nm" in text and "3 episodes x 8 frames" in text and "paper: 500 x 20" in text
    assert "* training: 3 episodes (60 frames) in 1.5 min" in text  # from the run's train_log.csv


def test_report_of_a_dynamic_run_uses_the_dynamic_paper_values(tiny_runs):
    _, runs = tiny_runs
    _, eval_dir, _ = runs["vvc_dynamic"]
    text = md.write_report(eval_dir, formats=("png", "pdf")).read_text()
    assert text.startswith("# VVC, dynamic NCPA")
    assert (eval_dir / "time_series.png").stat().st_size > 5000 and "](time_series.png)" in text
    for fig in ("modal_rms", "psf_contrast", "time_series"):  # PDF beside each PNG, on request
        assert (eval_dir / f"{fig}.pdf").read_bytes()[:5] == b"%PDF-"
    row = next(line for line in text.splitlines() if line.startswith("| fitting + delay |"))
    assert "| 99.62 |" in row
    assert not (eval_dir / "training_curve.png").exists()  # no CSV log in this run
    assert "training_curve.png" not in text


def test_index_pairs_an_svc_and_a_vvc_run_of_one_mode(tiny_runs, tmp_path):
    _, runs = tiny_runs
    svc_eval = runs["svc_static"][1]
    vvc = make_dummy_run(tmp_path / "vvc", "coronagraph=vvc", agent="fitting_delay")
    vvc_eval, _ = ev.evaluate_run(vvc, [*QUICK, "evaluate.report=false"], log=lambda *a: None)
    text = md.write_index(tmp_path, [svc_eval, vvc_eval]).read_text()
    assert "](modal_rms_svc_vvc_static.png)" in text
    assert (tmp_path / "modal_rms_svc_vvc_static.png").stat().st_size > 5000


def test_index_over_a_directory_of_runs(tiny_runs):
    root, runs = tiny_runs
    paths = md.report_path(root)
    assert paths[-1] == root / "index.md" and len(paths) == 3
    text = (root / "index.md").read_text()
    # SVC static first, then VVC dynamic (the paper's order); links relative to the root.
    assert text.index("SVC static") < text.index("VVC dynamic")
    for link in _links(text):
        assert (root / link).is_file(), link
    assert "99.74" in text and "99.62" in text
    assert ": 3 episodes (60 frames) in 1.5 min" in text  # the SVC run's training budget


def test_report_cli_errors_are_one_line(tmp_outputs, capsys):
    (tmp_outputs / "nothing").mkdir()
    run = make_dummy_run(tmp_outputs)  # a run without evaluation
    for target, message in [("", "run= is required"), ("nowhere", "run=nowhere: no such directory"),
                            ("nothing", "neither an evaluation"), (str(run), "no evaluation yet")]:
        with pytest.raises(SystemExit) as exc:
            rp.run(compose("report", [f"run={target}"] if target else []))
        assert exc.value.code == 2
        lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert len(lines) == 1 and message in lines[0], lines


def test_report_is_rebuilt_from_copied_eval_directory(tiny_runs, tmp_path):
    """An eval directory is self-contained: a copy elsewhere renders (no training curve then)."""
    _, runs = tiny_runs
    _, eval_dir, _ = runs["svc_static"]
    copy = shutil.copytree(eval_dir, tmp_path / "copy")
    for png in copy.glob("*.png"):
        png.unlink()
    text = md.write_report(copy).read_text()
    assert (copy / "psf_contrast.png").is_file() and "modal_rms.png" in text
    json.loads((copy / "summary.json").read_text())


@pytest.mark.skipif(not PAPER_TEX.is_file(), reason="the paper's .tex is not beside the repository")
def test_paper_numbers_are_those_of_the_paper_text():
    tex = PAPER_TEX.read_text()
    for (cor, mode), controllers in PAPER.items():
        for name, values in controllers.items():
            for key, value in values.items():
                text = f"{value:g}" if key != "rmse_std_nm" else f"{value:.0f}"
                assert re.search(rf"(?<![\d.]){re.escape(text)}(?![\d])", tex), (cor, mode, name, key, value)
    assert "74.9~$\\pm$~33" in tex and "131.2~$\\pm$~49" in tex and "67.6~$\\pm$~22" in tex and "105.8~$\\pm$~17" in tex
    assert "266 $\\pm$ 9" in tex
    assert "x=500$ episodes of $t=20$" in tex and "first 500 timesteps" in tex


def test_the_report_says_when_the_agent_is_worse_than_open_loop(tmp_path):
    summary = {"agent": "po4ncpa", "config": {"agent": {"warmup_episodes": 40}},
               "controllers": {"po4ncpa": {"strehl_percent": 70.47}, "open_loop": {"strehl_percent": 88.40}}}
    log = tmp_path / "train_log.csv"
    log.write_text("episode,frames,wall_time_s\n" + "".join(f"{k},{20 * (k + 1)},{k}\n" for k in range(40)))
    text = md.worse_than_open_loop(summary, log)
    assert text.startswith("PO4NCPA is worse than open loop (70.47 % against 88.40 % Strehl)")
    assert "trained for 40 episodes, all inside its 40-episode warm-up" in text
    log.write_text("episode,frames,wall_time_s\n" + "".join(f"{k},{20 * (k + 1)},{k}\n" for k in range(300)))
    assert "trained for 300 episodes; too few for this system" in md.worse_than_open_loop(summary, log)
    assert "budget is unknown" in md.worse_than_open_loop(summary, None)
    summary["controllers"]["po4ncpa"]["strehl_percent"] = 92.19
    assert md.worse_than_open_loop(summary, log) is None
    # Evaluated on another system than the run beside the log was trained on: that is the reason.
    from po4ncpa_cli.config import to_yaml

    (tmp_path / ".hydra").mkdir()
    (tmp_path / ".hydra" / "config.yaml").write_text(to_yaml(compose("train", ["telescope=tiny"])))
    summary["config"] = __import__("omegaconf").OmegaConf.to_container(
        compose("train", ["telescope=tiny", "camera.star_magnitude=7"]), resolve=True)
    summary["controllers"]["po4ncpa"]["strehl_percent"] = 81.86
    assert "evaluated on another system than it was trained on (camera.star_photons=3670000000.0 (here 1461" in \
        md.worse_than_open_loop(summary, log)


def test_report_of_a_run_evaluated_at_several_magnitudes_draws_the_sweep(tmp_path):
    run = make_dummy_run(tmp_path, agent="fitting_delay")
    quiet = [*QUICK, "evaluate.report=false"]
    for mag in (4, 1):
        ev.evaluate_run(run, [*quiet, f"camera.star_magnitude={mag}", f"evaluate.out_dir={run}/eval/m{mag}"],
                        log=lambda *a: None)
    # Another protocol is not part of the sweep (it differs in more than the star's flux).
    ev.evaluate_run(run, [*quiet, "eval.static.steps=6", f"evaluate.out_dir={run}/eval/a_other"], log=lambda *a: None)
    paths = md.report_path(run)
    assert paths == [run / "eval" / "m4" / "report.md", run / "eval" / "magnitude_sweep.md"]
    text = paths[1].read_text()
    assert (run / "eval" / "magnitude_sweep.png").stat().st_size > 5000 and "](magnitude_sweep.png)" in text
    rows = [line for line in text.splitlines() if line.startswith("| ") and line[2].isdigit()]
    assert [r.split(" | ")[:2] for r in rows] == [["| 1", "3.67e+09"], ["| 4", "2.32e+08"]]   # 3.67e9 / 10^1.2
    assert "`m1`" in text and "`m4`" in text and "a_other" not in text
