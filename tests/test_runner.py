"""The one episode loop: evaluation figures pinned across refactorings, and ``make bench-learning``
reporting exactly what ``po4ncpa evaluate`` reports for the same run and screens."""

from __future__ import annotations

import numpy as np
import pytest

from po4ncpa_cli.commands import evaluate as ev
from po4ncpa_cli.commands.train import run as train
from po4ncpa_cli.config import compose
from po4ncpa_cli.io.storage import read_episodes
from po4ncpa_cli.runner import FIRST_KEPT_FRAME
from po4ncpa_cli.tools.bench_learning import evaluate_run as bench_evaluate

from .conftest import tiny_training
from .test_evaluate import make_dummy_run

#: Figures of the three baselines on a tiny VVC with dynamic NCPA, without photon noise (3
#: episodes of 12 frames, the first 3 left out, reference HCIPy engine), as the package computed
#: them before its restructuring into one episode loop (commit a89911c); the episode files and
#: summary of a trained agent on fixed seeds were checked bit-identical then too. Without noise:
#: a Poisson draw turns a last-bit difference of its mean (BLAS threads, vector instructions)
#: into a whole photon. Tolerance 1e-8 relative: float64 arithmetic summed in another order by
#: one BLAS thread instead of two (make test's workers) moves them by up to 3.7e-9 (measured: the
#: median RMSE of fitting + delay on the frozen-flow screen; the float32 frames' sum 1.0e-9),
#: the figures are pinned to catch a changed computation, not a changed rounding. Pinned again
#: (2026-12-18) when the HCIPy engine's frozen flow was turned to move towards
#: ncpa.wind_direction_deg, as the torch engine's does (it had moved the other way).
PINNED = {
    "open_loop": {"strehl_percent": 86.8644352779887, "median_rmse_nm": 633.0578574619639,
                  "images_sum": 8729648954.498947, "mean_psf_sum": 10569791303.229607},
    "fitting": {"strehl_percent": 98.46356634128082, "median_rmse_nm": 0.0,
                "images_sum": 4606110351.1654625, "mean_psf_sum": 10560335419.69495},
    "fitting_delay": {"strehl_percent": 98.4372283999172, "median_rmse_nm": 25.66932046918309,
                      "images_sum": 4619704485.846794, "mean_psf_sum": 10560264427.814919},
}


def test_evaluation_figures_are_pinned(tmp_path):
    run = make_dummy_run(tmp_path, "coronagraph=vvc", "ncpa=dynamic", "camera.noise=false", agent="fitting_delay")
    eval_dir, summary = ev.evaluate_run(run, ["eval.dynamic.episodes=3", "eval.dynamic.steps=12", "eval.dynamic.discard=3",
                                              "evaluate.batch_episodes=2", "evaluate.engine=hcipy", "evaluate.report=false",
                                              "evaluate.controllers=[open_loop,fitting,fitting_delay]"], log=lambda *a: None)
    for name, pinned in PINNED.items():
        s = summary["controllers"][name]
        eps, _ = read_episodes(eval_dir / summary["files"][name])
        got = {"strehl_percent": s["strehl_percent"], "median_rmse_nm": s["median_rmse_nm"],
               "images_sum": float(sum(e["images"].astype(np.float64).sum() for e in eps)),
               "mean_psf_sum": float(sum(e["mean_psf"].sum() for e in eps))}
        assert got == pytest.approx(pinned, rel=1e-8, abs=1e-9), name


def test_bench_learning_reports_what_po4ncpa_evaluate_reports(tmp_path):
    cfg = compose("train", tiny_training(True, "coronagraph=vvc", "train.episodes=2", "train.num_envs=2",
                                         f"train.run_dir={tmp_path / 'run'}"))
    run_dir = train(cfg)
    bench = bench_evaluate(run_dir, episodes=3, seed=7, num_envs=2)
    steps = int(cfg.sim.episode_steps)
    _, summary = ev.evaluate_run(run_dir, ["eval.static.episodes=3", f"eval.static.steps={steps + 1}",
                                           f"eval.static.discard={FIRST_KEPT_FRAME}", "eval.seed=7", "eval.first_episode=0",
                                           "evaluate.checkpoint=latest", "evaluate.batch_episodes=2", "evaluate.report=false"],
                                 log=lambda *a: None)
    assert list(bench["controllers"]) == summary["controller_order"] == ["po4ncpa", "phase_diversity", "open_loop", "fitting",
                                                                                   "fitting_delay"]
    for name, row in bench["controllers"].items():
        s = summary["controllers"][name]
        assert row["strehl"] == s["strehl_percent"] / 100 and row["modal_rmse_nm_median"] == s["median_rmse_nm"], name
    # Different screens give different figures: the comparison above is not between constants.
    assert bench["controllers"]["open_loop"]["strehl"] != bench["controllers"]["fitting"]["strehl"]
