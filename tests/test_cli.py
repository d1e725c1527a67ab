"""The console script and configuration errors (issue 2): one line, exit 2, no traceback."""

from __future__ import annotations

import subprocess
import sys

import pytest

from po4ncpa_cli.cli import split_overrides
from po4ncpa_cli.config import ConfigError, compose


def po4ncpa(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "po4ncpa_cli.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=300)


@pytest.mark.parametrize("args", [(), ("frobnicate",)])
def test_no_or_unknown_subcommand_lists_subcommands(args):
    res = po4ncpa(*args)
    assert res.returncode == 2
    for sub in ("train", "evaluate", "report", "analyze", "inspect"):
        assert sub in res.stderr


BAD = [
    (("coronagraph=foo",), "coronagraph=foo is not an option; choose one of: none, svc, vvc"),
    (("ncpa=windy",), "ncpa=windy is not an option; choose one of: dynamic, static"),
    (("telescope.pupil_pixels=-3",), "telescope.pupil_pixels=-3 is not allowed"),
    (("telescope.pupil_pixels=abc",), "telescope.pupil_pixels"),
    (("ncpa.r0_m=0",), "ncpa.r0_m=0 is not allowed: must be in [1e-06, 1e+06] metres"),
    (("ncpa.r0_m=-95",), "ncpa.r0_m=-95 is not allowed"),
    (("dm.n_modes=300",), "dm.n_modes=300 is not allowed"),
    (("camera.noise=maybe",), "camera.noise"),
    (("telescope.pupil_pixel=64",), "telescope.pupil_pixel is not a config key"),
    (("seed=-1",), "seed=-1 is not allowed"),
    (("device=tpu",), "device='tpu' is not allowed"),
]


@pytest.mark.parametrize("overrides,message", BAD)
def test_bad_input_is_one_line_error(overrides, message):
    with pytest.raises(ConfigError) as err:
        compose("inspect", overrides)
    assert message in str(err.value)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("overrides,message", BAD[:3] + BAD[8:9])
def test_cli_bad_input_exit_2_without_traceback(overrides, message):
    res = po4ncpa("inspect", *overrides)
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and message in lines[0]


def test_cli_multirun_checks_every_sweep_value():
    res = po4ncpa("inspect", "-m", "coronagraph=svc,bogus")
    assert res.returncode == 2 and "coronagraph=bogus is not an option" in res.stderr


def test_cfg_job_prints_composed_config():
    res = po4ncpa("train", "--cfg", "job", "coronagraph=vvc", "ncpa=dynamic")
    assert res.returncode == 0, res.stderr
    assert "type: vvc" in res.stdout and "mode: dynamic" in res.stdout and "pupil_pixels: 128" in res.stdout


def test_evaluate_cfg_job_prints_the_runs_own_config(tmp_path):
    """``po4ncpa evaluate run=<run> --cfg job``: the run's telescope, coronagraph and DM, not the
    defaults; the evaluation's overrides on top."""
    from po4ncpa_cli.config import compose
    from po4ncpa_cli.config.compose import to_yaml

    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "config.yaml").write_text(to_yaml(compose("train", ["telescope=tiny", "coronagraph=vvc",
                                                                          "dm.gain=0.9"])))
    res = po4ncpa("evaluate", f"run={run}", "eval.static.episodes=7", "--cfg", "job")
    assert res.returncode == 0, res.stderr
    assert "pupil_pixels: 48" in res.stdout and "type: vvc" in res.stdout and "gain: 0.9" in res.stdout
    assert "episodes: 7" in res.stdout and f"run: {run}" in res.stdout


@pytest.mark.parametrize("sub", ["train", "evaluate"])
def test_help_lists_the_subcommands_groups_and_each_keys_yaml_comment(sub, capsys):
    from po4ncpa_cli.cli import main

    with pytest.raises(SystemExit) as exit_:
        main([sub, "--help"])
    out = capsys.readouterr().out
    assert exit_.value.code == 0 and out.startswith(f"usage: po4ncpa {sub} ")
    assert "powered by Hydra" not in out
    assert "  coronagraph   none, svc*, vvc" in out
    # A key, its default and its comment in conf/telescope/elt.yaml.
    assert "  telescope.diameter_m = 39.3\n      Pupil diameter in metres; the pupil grid spans exactly this." in out
    # Only the groups the subcommand reads: eval/ belongs to evaluate.
    assert ("  eval          paper, quick*" in out) == (sub == "evaluate")
    assert ("  train.episodes = 300" in out) == (sub == "train")
    # A comment above a defaults-list item (the Lyot stop's group) belongs to it, not to the next key.
    assert "  coronagraph.type = svc\n      The Lyot stop" not in out and "  coronagraph.type = svc\n" in out


def test_version_is_the_installed_distributions(capsys):
    from importlib.metadata import version

    from po4ncpa_cli.cli import main

    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"po4ncpa {version('po4ncpa')}"


def test_split_overrides():
    assert split_overrides(["-m", "seed=0,1", "--cfg", "job", "a=b"]) == (["seed=0,1", "a=b"], True, True)
    assert split_overrides(["--help"])[2] is False


def test_inspect_writes_figures_and_prints_statistics(tmp_outputs):
    res = po4ncpa("inspect", "telescope=tiny", "inspect.screens=3", cwd=tmp_outputs)
    assert res.returncode == 0, res.stderr
    for word in ("NCPA RMS", "open-loop Strehl", "fitting Strehl", "raw peak rejection"):
        assert word in res.stdout
    pngs = sorted(p.name for p in (tmp_outputs / "outputs").rglob("*.png"))
    assert pngs == ["lyot_stop.png", "psf_images.png", "pupil.png", "raw_contrast.png"]
    assert "aberrations: none" in res.stdout and "sign asymmetry" in res.stdout


def test_inspect_pictures_the_asymmetric_stop_and_the_aberrations(tmp_outputs):
    res = po4ncpa("inspect", "telescope=tiny", "inspect.screens=2", "coronagraph=vvc", "coronagraph/lyot=alf",
                  "aberrations=elt_like", "camera.star_magnitude=3", cwd=tmp_outputs)
    assert res.returncode == 0, res.stderr
    for line in ("(2 opaque bars: asymmetric stop)", "5.82e+08 photons per frame (N-band magnitude 3)",
                 "sign asymmetry", "low-wind effect (episode 0)", "amplitude errors (episode 0): 1.00 % RMS",
                 "AO residuals: 100 nm RMS per sub-frame", "aberrations figure:"):
        assert line in res.stdout, line
    (fig,) = (tmp_outputs / "outputs").rglob("aberrations.png")
    assert fig.stat().st_size > 20_000     # four panels: petal screen, amplitude map, frame without / with AO


def test_the_private_hydra_function_the_cli_wraps_still_exists():
    """No public Hydra API turns OS errors in Hydra's own steps (run directory, .hydra/, log) into
    one line; cli._guard_hydra_os_errors wraps hydra._internal.utils.run_and_report. If a Hydra
    upgrade moves it, this fails here rather than the guard silently doing nothing."""
    from hydra._internal import utils

    from po4ncpa_cli.cli import _guard_hydra_os_errors

    assert callable(getattr(utils, "run_and_report", None))
    _guard_hydra_os_errors()
    assert getattr(utils.run_and_report, "_po4ncpa_guard", False)


def test_the_console_script_starts_without_torch_or_hcipy():
    """What ``main()`` imports before a job (``--help``, ``--version``, the override checks) loads
    neither torch nor HCIPy: the console script answers in about a second (4 s with torch)."""
    code = ("import sys, po4ncpa_cli.cli, po4ncpa_cli.io.resume, po4ncpa_cli.config.help; "
            "print(sorted(m for m in ('torch', 'hcipy') if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and res.stdout.strip() == "[]", res.stdout + res.stderr
