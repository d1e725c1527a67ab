"""``po4ncpa evaluate``: protocol, same screens and noise for every controller, episode files,
summary.json, one-line errors, and no partial file after an interruption (issue 4)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from omegaconf import OmegaConf

from po4ncpa_cli import evaluation
from po4ncpa_cli.commands import evaluate as ev
from po4ncpa_cli.config import compose, recorded_config, to_yaml
from po4ncpa_cli.errors import UserError
from po4ncpa_cli.io.storage import read_attrs, read_episodes

#: A tiny system: 48-pixel pupil, 6 modes; fast enough for the default test run.
TINY = ("telescope=tiny", "dm.n_modes=6")
#: A short protocol: 3 static episodes of 8 frames (2 left out), 2 dynamic episodes of 12 (3 left
#: out), on the reference HCIPy engine (float64: exact equalities hold).
QUICK = ("eval.static.episodes=3", "eval.static.steps=8", "eval.static.discard=2", "eval.dynamic.episodes=2",
         "eval.dynamic.steps=12", "eval.dynamic.discard=3", "evaluate.batch_episodes=2", "evaluate.engine=hcipy")
SUMMARY_KEYS = {"strehl_percent", "strehl_median_percent", "strehl_mean_percent", "median_rmse_nm", "rmse_std_nm",
                "rmse_min_nm", "rmse_max_nm", "modal_rms_nm", "modal_mean_nm", "modal_std_nm", "contrast",
                "contrast_noisy", "median_residual_rms_nm", "episodes", "frames_per_episode", "retained_frames"}


def make_dummy_run(root: Path, *overrides: str, agent: str = "open_loop", tiny: bool = True) -> Path:
    """A train run directory holding only ``.hydra/config.yaml`` (the composed train config)."""
    run = Path(root) / f"run_{agent}"
    (run / ".hydra").mkdir(parents=True, exist_ok=True)
    cfg = compose("train", [*(TINY if tiny else ()), f"agent={agent}", *overrides])
    (run / ".hydra" / "config.yaml").write_text(to_yaml(cfg))
    return run


def po4ncpa(*args, cwd=None, timeout=300):
    return subprocess.run([sys.executable, "-m", "po4ncpa_cli.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=timeout)


@pytest.fixture(scope="module")
def static_eval(tmp_path_factory):
    """One static evaluation of a dummy run (agent = open loop), report included."""
    run = make_dummy_run(tmp_path_factory.mktemp("static"))
    eval_dir, summary = ev.evaluate_run(run, list(QUICK), log=lambda *a: None)
    return run, eval_dir, summary


def test_evaluation_writes_episode_files_summary_and_report(static_eval):
    run, eval_dir, summary = static_eval
    assert eval_dir.parent == run / "eval"
    names = ["open_loop", "phase_diversity", "fitting", "fitting_delay"]  # the run's agent is open loop: evaluated once
    assert summary["controller_order"] == names
    for f in [f"episodes_{n}.h5" for n in names] + ["summary.json", "config.yaml", "overrides.yaml", "report.md"]:
        assert (eval_dir / f).is_file(), f
    on_disk = json.loads((eval_dir / "summary.json").read_text())
    assert on_disk["schema"] == "po4ncpa-eval-summary" and on_disk["schema_version"] == 1
    assert on_disk["protocol"] == {"mode": "static", "episodes": 3, "steps": 8, "discard": 2, "seed": 0,
                                   "first_episode": 100000}
    assert on_disk["noll_indices"] == [2, 3, 4, 5, 6, 7] and on_disk["radial_orders"] == [1, 1, 2, 2, 2, 3]
    assert on_disk["config"]["telescope"]["pupil_pixels"] == 48 and "hcipy" in on_disk["packages"]
    for name in names:
        s = on_disk["controllers"][name]
        assert SUMMARY_KEYS <= set(s), name
        assert len(s["modal_rms_nm"]) == len(s["modal_mean_nm"]) == len(s["modal_std_nm"]) == 6
        assert len(s["contrast"]["separation_lambda_d"]) == len(s["contrast"]["raw_contrast"]) > 10
        assert s["retained_frames"] == 3 * 6
    ol, fit = on_disk["controllers"]["open_loop"], on_disk["controllers"]["fitting"]
    # Open loop leaves the whole modal NCPA; fitting removes it exactly (err = 0) and leaves only
    # the fitting error: a higher Strehl and a deeper contrast.
    assert fit["median_rmse_nm"] == pytest.approx(0.0, abs=1e-6) and ol["median_rmse_nm"] > 100
    assert fit["strehl_percent"] > ol["strehl_percent"]
    assert np.mean(fit["contrast"]["raw_contrast"]) < np.mean(ol["contrast"]["raw_contrast"])
    # The averaged PSF read on axis is the mean exact Strehl (open loop: tip/tilt included).
    for s in (fit, ol):
        assert s["strehl_percent"] == pytest.approx(s["strehl_mean_percent"], abs=1e-6)


def test_every_controller_sees_the_same_screens_and_noise(static_eval):
    _, eval_dir, _ = static_eval
    eps = {n: read_episodes(eval_dir / f"episodes_{n}.h5")[0] for n in ("open_loop", "fitting", "fitting_delay")}
    for k in range(3):
        ref = eps["open_loop"][k]
        assert ref["episode"] == 100000 + k
        for name in ("fitting", "fitting_delay"):
            np.testing.assert_allclose(eps[name][k]["ncpa_coeffs"], ref["ncpa_coeffs"], rtol=1e-12, atol=1e-22)
        # Static: one screen per episode, different between episodes.
        np.testing.assert_array_equal(ref["ncpa_coeffs"], np.broadcast_to(ref["ncpa_coeffs"][0], ref["ncpa_coeffs"].shape))
        assert not np.allclose(ref["ncpa_coeffs"][0], eps["open_loop"][(k + 1) % 3]["ncpa_coeffs"][0])
        # Frame 0 is taken with the flat DM; the command from frame t acts on frame t + 1.
        for name in eps:
            assert not eps[name][k]["dm_coeffs"][0].any()
        np.testing.assert_allclose(eps["fitting_delay"][k]["dm_coeffs"][1], ref["ncpa_coeffs"][0])
        # On a static screen fitting and fitting + delay command the same from frame 1 on, so with
        # the same noise seeds their noisy frames are identical, frame 0 (flat DM) included.
        np.testing.assert_array_equal(eps["fitting"][k]["images"], eps["fitting_delay"][k]["images"])
        np.testing.assert_array_equal(eps["fitting"][k]["images"][0], ref["images"][0])
        assert not np.array_equal(eps["fitting"][k]["images"][1], ref["images"][1])


def test_evaluation_is_reproducible_and_avoids_training_screens(static_eval, tmp_path):
    run, eval_dir, _ = static_eval
    again, _ = ev.evaluate_run(run, [*QUICK, "evaluate.report=false", "evaluate.controllers=[open_loop]"],
                               log=lambda *a: None)
    first = read_episodes(eval_dir / "episodes_open_loop.h5")[0]
    second = read_episodes(again / "episodes_open_loop.h5")[0]
    for a, b in zip(first, second):
        np.testing.assert_array_equal(a["images"], b["images"])
    # The training screens of the same seed (episodes 0, 1, ...) are others.
    from po4ncpa_cli.sim.simulator import Simulator

    sim = Simulator(OmegaConf.load(eval_dir / "config.yaml"), num_envs=1)
    sim.reset_one(0, 0, 0)
    _, _, info = sim.observe()
    assert not np.allclose(info["ncpa_coeffs"][0], first[0]["ncpa_coeffs"][0])


def test_torch_engine_gives_the_reference_figures(static_eval):
    """The default evaluation engine (batched torch, float32) against the HCIPy reference."""
    run, eval_dir, summary = static_eval
    _, fast = ev.evaluate_run(run, [*QUICK, "evaluate.engine=torch", "evaluate.report=false"], log=lambda *a: None)
    assert fast["config"]["sim"]["engine"] == "torch"
    for name, ref in summary["controllers"].items():
        got = fast["controllers"][name]
        if name == "phase_diversity":
            # It acts on the images: its fit follows their float32 rounding (1e-7 against HCIPy's
            # float64), so its commands, not only its figures, differ a little.
            assert got["strehl_percent"] == pytest.approx(ref["strehl_percent"], abs=0.05)
            continue
        assert got["strehl_percent"] == pytest.approx(ref["strehl_percent"], abs=1e-3)
        assert got["median_rmse_nm"] == pytest.approx(ref["median_rmse_nm"], rel=1e-5, abs=1e-3)
        np.testing.assert_allclose(got["modal_rms_nm"], ref["modal_rms_nm"], rtol=1e-5, atol=1e-3)
        np.testing.assert_allclose(got["contrast"]["raw_contrast"], ref["contrast"]["raw_contrast"], rtol=1e-4)


def test_episode_file_layout_round_trips_with_plain_h5py(static_eval):
    _, eval_dir, summary = static_eval
    path = eval_dir / "episodes_fitting.h5"
    episodes, attrs = read_episodes(path)
    assert attrs["schema"] == "po4ncpa-episodes" and attrs["schema_version"] == 2
    assert attrs["controller"] == "fitting" and attrs["kind"] == "evaluation" and attrs["seed"] == 0
    assert json.loads(attrs["protocol"]) == summary["protocol"]
    assert OmegaConf.create(attrs["config_yaml"]).telescope.pupil_pixels == 48
    assert "numpy" in json.loads(attrs["packages"])
    with h5py.File(path, "r") as f:
        assert sorted(f["episodes"]) == ["100000", "100001", "100002"]
        g = f["episodes/100001"]
        assert (g.attrs["episode"], g.attrs["controller"], g.attrs["seed"]) == (100001, "fitting", 0)
        shapes = {k: g[k].shape for k in g}
        assert shapes["images"] == (8, 33, 33) and g["images"].dtype == np.float32
        assert shapes["dm_coeffs"] == shapes["ncpa_coeffs"] == (8, 6)
        for key in ("strehl", "reward", "residual_rms", "time"):
            assert shapes[key] == (8,), key
        for key in ("mean_psf", "mean_image_noiseless", "final_psf", "final_image_noiseless"):
            assert shapes[key] == (33, 33), key
        np.testing.assert_array_equal(g["images"][()], episodes[1]["images"])
        np.testing.assert_allclose(g["time"][()], np.arange(8) * 0.1)
    # The per-episode means are over the retained frames; the PSF peak ratio is their Strehl.
    ep = episodes[0]
    ref_peak = summary["reference"]["psf_peak_photons"]
    assert ep["mean_psf"][16, 16] / ref_peak == pytest.approx(ep["strehl"][2:].mean(), rel=1e-9)


def test_dynamic_protocol_and_overrides_of_the_run_config(tmp_path):
    run = make_dummy_run(tmp_path, agent="fitting")
    eval_dir, summary = ev.evaluate_run(run, [*QUICK, "ncpa=dynamic", "camera.noise=false", "evaluate.report=false"],
                                        log=lambda *a: None)
    cfg = OmegaConf.load(eval_dir / "config.yaml")
    assert cfg.ncpa.mode == "dynamic" and cfg.camera.noise is False and cfg.agent.name == "fitting"
    assert summary["protocol"]["steps"] == 12 and summary["protocol"]["discard"] == 3
    c = summary["controllers"]
    assert c["fitting"]["retained_frames"] == 2 * 9
    # Frozen flow: the one-frame delay leaves a modal residual and costs Strehl.
    assert c["fitting"]["median_rmse_nm"] == pytest.approx(0.0, abs=1e-6)
    assert c["fitting_delay"]["median_rmse_nm"] > 1.0
    assert c["fitting"]["strehl_percent"] > c["fitting_delay"]["strehl_percent"] > c["open_loop"]["strehl_percent"]
    eps = read_episodes(eval_dir / "episodes_fitting_delay.h5")[0]
    np.testing.assert_allclose(eps[0]["dm_coeffs"][1:], eps[0]["ncpa_coeffs"][:-1])


def test_evaluation_config_merges_overrides_into_the_run_config():
    run_cfg = compose("train", [*TINY, "agent=fitting", "coronagraph=svc", "sim.engine=hcipy"])
    overrides = ["run=/somewhere", "coronagraph=vvc", "camera.noise=false", "eval=paper", "experiment=paper_svc_static",
                 "evaluate.batch_episodes=7", "ncpa.target_rms_nm=266"]
    composed = compose("evaluate", overrides)
    cfg = evaluation.evaluation_config(run_cfg, composed, overrides)
    assert cfg.coronagraph.type == "vvc" and cfg.camera.noise is False
    assert cfg.telescope.pupil_pixels == 48 and cfg.dm.n_modes == 6  # the run's, not evaluate's defaults
    assert cfg.agent.name == "fitting" and cfg.eval.static.episodes == 500 and cfg.evaluate.batch_episodes == 7
    assert cfg.ncpa.target_rms_nm == 266 and cfg.ncpa.mode == "static" and cfg.run == "/somewhere"
    # The evaluation's engine (evaluate.engine, torch by default) unless sim.engine is given.
    assert run_cfg.sim.engine == "hcipy" and cfg.sim.engine == "torch"
    for given, expected in ((["sim.engine=hcipy"], "hcipy"), (["evaluate.engine=null"], "hcipy")):
        assert evaluation.evaluation_config(run_cfg, compose("evaluate", given), given).sim.engine == expected


@pytest.mark.parametrize("make,args,message", [
    (None, (), "run= is required"),
    (None, ("run=does/not/exist",), "run=does/not/exist: no such directory"),
    ("empty", (), "not a train run directory (no .hydra/config.yaml)"),
    ("po4ncpa", (), "no checkpoint"),
    ("open_loop", ("eval.static.discard=30",), "eval.static.discard=30 is not allowed"),
])
def test_user_errors_are_one_line_exit_2_and_create_nothing(tmp_outputs, capsys, make, args, message):
    if make == "empty":
        (tmp_outputs / "empty").mkdir()
        args = ("run=empty",) + args
    elif make is not None:
        args = (f"run={make_dummy_run(tmp_outputs, agent=make).relative_to(tmp_outputs)}",) + args
    before = sorted(tmp_outputs.rglob("*"))
    with pytest.raises(SystemExit) as exc:
        ev.run(compose("evaluate", list(args)))
    assert exc.value.code == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and message in lines[0], lines
    assert sorted(tmp_outputs.rglob("*")) == before


@pytest.mark.slow  # 12-14 s (a subprocess); the fast suite keeps the in-process case run-missing (test_robustness)
def test_cli_run_pointing_nowhere_is_one_line_and_creates_nothing(tmp_path):
    res = po4ncpa("evaluate", "run=no/such/run", cwd=tmp_path)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert [line for line in res.stderr.splitlines() if line.strip()] == ["po4ncpa: error: run=no/such/run: no such directory"]
    assert list(tmp_path.iterdir()) == []


def _same_files(a: Path, b: Path) -> None:
    """Two evaluation directories hold the same episode files and summary (creation times, paths
    and wall times aside): every dataset, every attribute."""
    names = sorted(p.name for p in a.glob("episodes_*.h5"))
    assert names and names == sorted(p.name for p in b.glob("episodes_*.h5"))
    for name in names:
        with h5py.File(a / name, "r") as fa, h5py.File(b / name, "r") as fb:
            assert set(fa.attrs) == set(fb.attrs)
            for k, v in fa.attrs.items():
                if k not in ("created", "config_yaml"):  # config_yaml: evaluate.out_dir differs
                    np.testing.assert_array_equal(v, fb.attrs[k], err_msg=k)
            paths, fb_paths = [], []
            fa.visit(paths.append)
            fb.visit(fb_paths.append)
            assert paths == fb_paths
            for p in paths:
                if isinstance(fa[p], h5py.Dataset):
                    np.testing.assert_array_equal(fa[p][()], fb[p][()], err_msg=p)
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    for s in (sa, sb):
        for key in ("created", "eval_dir", "wall_time_s"):
            s.pop(key)
        s["config"]["evaluate"].pop("out_dir")
    assert sa == sb


def test_failure_while_writing_keeps_finished_batches_and_resumes(tmp_path, monkeypatch):
    """A crash inside the second batch's files: the first batch stays complete, nothing
    half-written and no summary remain; the same command into that directory resumes and ends
    with the files of an uninterrupted evaluation."""
    run = make_dummy_run(tmp_path)
    calls = {"n": 0}
    original = h5py.Group.create_dataset
    args = [*QUICK, "evaluate.controllers=[open_loop,fitting]", "evaluate.report=false"]

    def flaky(self, *a, **k):
        calls["n"] += 1
        # Inside the second batch's first file: batch files hold no /system arrays, so the first
        # batch's two files write 2 episodes x 12 datasets each (calls 1-48), the second batch's
        # first file 1 x 12 (calls 49-60).
        if calls["n"] == 55:
            raise KeyboardInterrupt("simulated interrupt while writing")
        return original(self, *a, **k)

    monkeypatch.setattr(h5py.Group, "create_dataset", flaky)
    with pytest.raises(KeyboardInterrupt) as exc:
        ev.evaluate_run(run, args, log=lambda *a: None)
    monkeypatch.undo()
    eval_dir = exc.value.eval_dir
    assert sorted(p.name for p in eval_dir.iterdir()) == ["config.yaml", "overrides.yaml", "partial"]
    assert sorted(p.name for p in (eval_dir / "partial").iterdir()) == ["batch_00000_fitting.h5",
                                                                        "batch_00000_open_loop.h5"]
    episodes, _ = read_episodes(eval_dir / "partial" / "batch_00000_open_loop.h5")  # complete and readable
    assert [e["episode"] for e in episodes] == [100000, 100001]
    # Another config into that directory is refused; the same one resumes.
    with pytest.raises(UserError, match="interrupted evaluation with eval.static.steps=8, not 9"):
        ev.evaluate_run(run, [*args, "eval.static.steps=9", f"evaluate.out_dir={eval_dir}"], log=lambda *a: None)
    # Batches evaluated with another checkpoint (here: a recorded SHA-256 that is not this run's) are refused.
    part = eval_dir / "partial" / "batch_00000_open_loop.h5"
    with h5py.File(part, "r+") as f:
        assert f.attrs["checkpoint_sha256"] == "none"  # a baseline agent has no checkpoint
        f.attrs["checkpoint_sha256"] = "0" * 64
    with pytest.raises(UserError, match="another checkpoint"):
        ev.evaluate_run(run, [*args, f"evaluate.out_dir={eval_dir}"], log=lambda *a: None)
    with h5py.File(part, "r+") as f:
        f.attrs["checkpoint_sha256"] = "none"
    lines = []
    ev.evaluate_run(run, [*args, f"evaluate.out_dir={eval_dir}"], log=lines.append)
    assert any("resuming" in line and "1 of 2 batches done" in line for line in lines), lines
    assert not (eval_dir / "partial").exists() and not (eval_dir / "eval.lock").exists()
    fresh, _ = ev.evaluate_run(run, [*args, f"evaluate.out_dir={tmp_path / 'fresh'}"], log=lambda *a: None)
    _same_files(eval_dir, fresh)
    with pytest.raises(UserError, match="holds a finished evaluation"):
        ev.evaluate_run(run, [*args, f"evaluate.out_dir={eval_dir}"], log=lambda *a: None)


def interrupted_after_first_batch(run: Path, args: list[str]) -> Path:
    """An evaluation of ``run`` with ``args`` stopped (KeyboardInterrupt) as its second batch is
    written: its eval dir, holding the first batch in ``partial/``."""
    import po4ncpa_cli.evaluation as evaluation

    original = evaluation.write_episodes

    def stop_at_batch_1(path, *a, **k):
        if Path(path).name.startswith("batch_00001"):
            raise KeyboardInterrupt("simulated interrupt")
        return original(path, *a, **k)

    evaluation.write_episodes = stop_at_batch_1
    try:
        with pytest.raises(KeyboardInterrupt) as exc:
            ev.evaluate_run(run, args, log=lambda *a: None)
    finally:
        evaluation.write_episodes = original
    return exc.value.eval_dir


def test_foreign_or_duplicated_batch_file_is_refused_and_after_removal_resumes_to_the_uninterrupted_files(
        tmp_path):
    """Batch files carry their identity (the recorded config, controller, batch index, episodes,
    checkpoint): a batch copied in from an evaluation with another seed, or a finished batch copied
    under the next index, is refused in one line naming the file; once it is removed the same
    command resumes and ends with the files of an uninterrupted evaluation."""
    run = make_dummy_run(tmp_path)
    args = [*QUICK, "eval.static.episodes=2", "evaluate.batch_episodes=1", "evaluate.controllers=[open_loop]",
            "evaluate.report=false"]
    other = interrupted_after_first_batch(run, [*args, "seed=1", f"evaluate.out_dir={tmp_path / 'other'}"])
    eval_dir = interrupted_after_first_batch(run, [*args, f"evaluate.out_dir={tmp_path / 'ev'}"])
    part0, part1 = (eval_dir / "partial" / f"batch_0000{i}_open_loop.h5" for i in (0, 1))
    resume = [*args, f"evaluate.out_dir={eval_dir}"]
    own = part0.read_bytes()
    part0.write_bytes((other / "partial" / part0.name).read_bytes())
    with pytest.raises(UserError, match=rf"^{part0} is not a batch of this evaluation \(seed 1, here 0\): remove it"):
        ev.evaluate_run(run, resume, log=lambda *a: None)
    part0.write_bytes(own)
    part1.write_bytes(own)  # batch 0 duplicated as batch 1
    with pytest.raises(UserError, match=rf"^{part1} is not a batch of this evaluation \(batch 0, here 1\)"):
        ev.evaluate_run(run, resume, log=lambda *a: None)
    part1.unlink()
    ev.evaluate_run(run, resume, log=lambda *a: None)
    fresh, _ = ev.evaluate_run(run, [*args, f"evaluate.out_dir={tmp_path / 'fresh'}"], log=lambda *a: None)
    _same_files(eval_dir, fresh)


def test_sigkill_mid_evaluation_then_resume_gives_the_uninterrupted_files(tmp_path):
    run = make_dummy_run(tmp_path)
    args = [*QUICK, "eval.static.episodes=5", "evaluate.batch_episodes=1", "evaluate.report=false",
            "evaluate.progress_every_s=0"]
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "po4ncpa_cli.cli", "evaluate", f"run={run}", *args,
                             f"evaluate.out_dir={killed}"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    try:
        deadline = time.time() + 120
        while len(list((killed / "partial").glob("batch_*.h5"))) < 6:  # two of five batches written
            assert proc.poll() is None, proc.stderr.read()
            assert time.time() < deadline
            time.sleep(0.05)
        proc.kill()
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL and not (killed / "summary.json").exists()
    ev.evaluate_run(run, [*args, f"evaluate.out_dir={killed}"], log=lambda *a: None)
    fresh, _ = ev.evaluate_run(run, [*args, f"evaluate.out_dir={tmp_path / 'fresh'}"], log=lambda *a: None)
    _same_files(killed, fresh)


@pytest.mark.slow  # 12-17 s; the fast suite keeps test_failure_while_writing_keeps_finished_batches_and_resumes
def test_sigterm_during_evaluation_keeps_batches_and_says_how_to_resume(tmp_path):
    run = make_dummy_run(tmp_path)
    proc = subprocess.Popen([sys.executable, "-m", "po4ncpa_cli.cli", "evaluate", f"run={run}", *QUICK,
                             "eval.static.episodes=400", "eval.static.steps=20", "evaluate.batch_episodes=50",
                             "evaluate.progress_every_s=0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=os.environ | {"PYTHONUNBUFFERED": "1"})
    try:
        deadline = time.time() + 120
        line = ""
        while "episodes x 20 frames" not in line:  # the simulation has started
            line = proc.stdout.readline()
            assert line or proc.poll() is None, proc.stderr.read()
            assert time.time() < deadline
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Resume: po4ncpa evaluate" in err and "Traceback" not in err
    assert [p for p in (run / "eval").rglob("*") if ".tmp-" in p.name] == []
    assert list((run / "eval").rglob("summary.json")) == []


@pytest.mark.slow
def test_fitting_and_fitting_delay_strehl_match_the_paper(tmp_path):
    """The paper's oracle baselines at the full ELT resolution (N = 128), quick protocol: static
    fitting (SVC 99.74 %) and dynamic fitting + delay (99.63 %) within 0.1 percentage point."""
    for mode, ctrl, paper in (("static", "fitting", 99.74), ("dynamic", "fitting_delay", 99.63)):
        run = make_dummy_run(tmp_path / mode, f"ncpa={mode}", agent="fitting", tiny=False)
        _, summary = ev.evaluate_run(run, [f"evaluate.controllers=[{ctrl}]", "evaluate.report=false", "camera.noise=false"],
                                     log=lambda *a: None)
        assert summary["controllers"][ctrl]["strehl_percent"] == pytest.approx(paper, abs=0.1), mode


H5PY_ONLY_CONTRAST = r"""
import json, sys
import h5py, numpy as np
with h5py.File(sys.argv[1], "r") as f:
    peak = f.attrs["offaxis_peak_photons"]                 # photons
    sep = f["system/separation_lambda_d"][()]              # (ny, nx) lambda/D
    dr = f.attrs["pixel_scale_lambda_d"]                   # one-pixel-wide rings
    mean = np.mean([g["mean_image_noiseless"][()] for g in f["episodes"].values()], axis=0)
    assert f["episodes/100000/images"].attrs["units"] == "photons per pixel"
contrast = mean / peak
r = np.round(sep / dr, 9)                               # pixels; a pixel on a ring's edge goes outward
ring = np.floor(r).astype(int)
profile = [float(contrast[ring == k].mean()) for k in range(int(np.ceil(r.max()))) if (ring == k).any()]
assert "po4ncpa_cli" not in sys.modules
print(json.dumps(profile))
"""


def test_a_user_with_h5py_alone_computes_the_raw_contrast(static_eval):
    _, eval_dir, summary = static_eval
    res = subprocess.run([sys.executable, "-c", H5PY_ONLY_CONTRAST, str(eval_dir / "episodes_open_loop.h5")],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    mine = np.array(json.loads(res.stdout))
    theirs = np.array(summary["controllers"]["open_loop"]["contrast"]["raw_contrast"])
    theirs = theirs[np.isfinite(theirs)]
    # The same rings as hcipy.radial_profile: equal up to float rounding.
    np.testing.assert_allclose(mine, theirs, rtol=1e-9)


def test_minari_export_reads_back_as_the_episode_file(static_eval, tmp_path, monkeypatch):
    import minari

    from po4ncpa_cli.tools.minari_export import main

    _, eval_dir, _ = static_eval
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    path = eval_dir / "episodes_fitting.h5"
    assert main([str(path), "--dataset-id", "po4ncpa/tiny/fitting-v0"]) == 0
    dataset = minari.load_dataset("po4ncpa/tiny/fitting-v0")
    episodes, _ = read_episodes(path)
    assert dataset.total_episodes == 3 and dataset.total_steps == 3 * 7
    # The dataset's environment is the files' system, its spaces' dtypes the dataset's.
    env = dataset.recover_environment()
    assert env.action_space.dtype == np.float32 and dataset.action_space == env.action_space
    assert dataset.observation_space == env.observation_space and env.spec.max_episode_steps == 7
    recorded = read_attrs(path)["config_yaml"]
    assert env.unwrapped.cfg.coronagraph == recorded_config(recorded).coronagraph
    for got, ep in zip(dataset.iterate_episodes(), episodes):
        np.testing.assert_array_equal(got.observations, ep["images"])          # (8, 33, 33) photons
        assert got.actions.dtype == np.float32                                  # the action space's dtype
        np.testing.assert_array_equal(got.actions, ep["dm_coeffs"][1:].astype(np.float32))  # (7, 6) metres
        np.testing.assert_array_equal(got.rewards, ep["reward"][1:])
        assert got.truncations[-1] and not got.truncations[:-1].any() and not got.terminations.any()
        np.testing.assert_array_equal(got.infos["strehl"], ep["strehl"])
    # It steps, through the dataset's own episode: replayed, it sees the recorded frames.
    ep, got = episodes[0], next(dataset.iterate_episodes())
    obs, _ = env.reset(seed=int(ep["seed"]), options={"episode": int(ep["episode"])})
    np.testing.assert_allclose(obs, got.observations[0], rtol=1e-5)
    steps = 0
    for t, action in enumerate(got.actions):
        obs, reward, terminated, truncated, _ = env.step(action)
        steps += 1
        np.testing.assert_allclose(obs, got.observations[t + 1], rtol=1e-4, atol=1e-3)
        if terminated or truncated:
            break
    assert steps == 7 and truncated
    assert main([str(path), "--dataset-id", "po4ncpa/tiny/fitting-v0"]) == 2  # exists: one line, refused


def test_printed_resume_command_reads_back_as_the_same_paths_in_the_shell_and_in_hydra(tmp_path):
    """The ``Resume:`` line of an interrupted evaluation, for a run and an eval directory whose
    names hold a space, non-ASCII letters, a quote, ``=`` and ``,``: split as a shell would, each
    override parses (Hydra's own parser) to the very paths."""
    import shlex

    from hydra.core.override_parser.overrides_parser import OverridesParser

    run = tmp_path / "résumé run" / "seed=0,coronagraph=vvc"
    eval_dir = tmp_path / "it's eval"
    words = shlex.split(ev.resume_command(run, ["eval.static.episodes=3", "evaluate.out_dir=x"], eval_dir))
    assert words[:3] == ["po4ncpa", "evaluate", words[2]] and words[3] == "eval.static.episodes=3"
    parser = OverridesParser.create()
    values = {o.key_or_group: o.value() for o in parser.parse_overrides([words[2], words[-1]])}
    assert values == {"run": str(run.resolve()), "evaluate.out_dir": str(eval_dir)}
    assert shlex.split(ev.resume_command("none", [], eval_dir))[2] == "run=none"


def test_a_received_runs_agent_settings_are_range_checked(tmp_path):
    """A run directory from elsewhere whose recorded agent has a value the training would refuse
    (``agent.obs_transform: foo``) is refused by ``po4ncpa evaluate`` in one line naming the file
    and the key, not run with some other setting."""
    cfg = compose("train", ["agent=po4ncpa", "telescope=tiny"])
    cfg.agent.obs_transform = "foo"
    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "config.yaml").write_text(to_yaml(cfg))
    with pytest.raises(UserError, match=r"config\.yaml: agent\.obs_transform='foo' is not allowed: must be "):
        evaluation.load_run_config(run)


def test_a_kill_while_writing_the_first_records_or_after_the_summary_leaves_a_folder_that_resumes(tmp_path):
    """The evaluation's own leftovers after a SIGKILL are its own, and cleaned: the temporary file
    of ``config.yaml`` (killed while writing its first records) does not make the folder someone
    else's; ``partial/`` of batch files beside a finished summary (killed before its clean-up) is
    removed. Someone else's file beside them still refuses the folder."""
    from po4ncpa_cli.evaluation import prepare_eval_dir

    cfg = compose("evaluate", ["run=none", "telescope=tiny", "dm.n_modes=5"])
    killed = tmp_path / "killed"
    killed.mkdir()
    (killed / "overrides.yaml").write_text("[]\n")
    (killed / "config.yaml.tmp-4242").write_text("half a config")
    assert prepare_eval_dir(killed, cfg, []) == ([], cfg)
    assert sorted(p.name for p in killed.iterdir()) == ["config.yaml", "overrides.yaml"]

    finished = tmp_path / "finished"
    (finished / "partial").mkdir(parents=True)
    for name in ("config.yaml", "summary.json", "partial/batch_00000_fitting.h5", "partial/batch_00001_fitting.h5.tmp-7"):
        (finished / name).write_text("x")
    with pytest.raises(UserError, match="holds a finished evaluation"):
        prepare_eval_dir(finished, cfg, [])
    assert not (finished / "partial").exists()

    theirs = tmp_path / "theirs"
    theirs.mkdir()
    (theirs / "config.yaml.tmp-4242").write_text("x")
    (theirs / "notes.txt").write_text("theirs")
    with pytest.raises(UserError, match="holds no evaluation"):
        prepare_eval_dir(theirs, cfg, [])
    assert sorted(p.name for p in theirs.iterdir()) == ["config.yaml.tmp-4242", "notes.txt"]
