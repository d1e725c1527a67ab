"""Files received from elsewhere are data, never a way out (issue 34, item 3).

A received episode file must be self-contained (no external or soft link, no virtual dataset, no
external raw storage), declare no more data than its bytes can hold and the layout gives it, and
be a regular file; a FIFO named like one of the run's files is refused at once instead of
blocking; writes never go through a symbolic link out of the folder written. Each case is one
line, reads nothing outside the file (the secret's bytes appear nowhere) and leaves the victim
files byte-identical. Every test runs under an alarm, so a regression fails instead of hanging.
"""

from __future__ import annotations

import os
import shutil
import signal
import sys
import tracemalloc
from pathlib import Path

import h5py
import numpy as np
import pytest

from tests.conftest import evaluated_template

from po4ncpa_cli.api import load_episodes
from po4ncpa_cli.errors import UserError
from po4ncpa_cli.io.storage import read_attrs, read_episodes, read_system, write_episodes
from po4ncpa_cli.io.files import StorageError, atomic_path, open_regular, write_text_atomic

SECRET = b"SECRET-0123456789-do-not-read-" * 40  # 1200 bytes of the user's own text
TINY = ["telescope=tiny", "dm.n_modes=5", "camera.noise=false"]


@pytest.fixture(autouse=True)
def alarm():
    """Every test ends within 60 s: a FIFO that blocks a reader fails the test instead of hanging it."""
    def timeout(signum, frame):
        raise TimeoutError("blocked: a reader waited on a FIFO or a link out of the file")

    previous = signal.signal(signal.SIGALRM, timeout)
    signal.alarm(60)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, previous)


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------
def episode(k: int = 0, steps: int = 3, n_modes: int = 5, pixels: int = 33) -> dict:
    rng = np.random.default_rng(k)
    return {"episode": k, "controller": "open_loop", "seed": 0,
            "images": rng.random((steps, pixels, pixels), dtype=np.float32), "dm_coeffs": np.zeros((steps, n_modes)),
            "ncpa_coeffs": rng.normal(size=(steps, n_modes)) * 1e-7, "strehl": np.full(steps, 0.9),
            "reward": -rng.random(steps), "mean_psf": rng.random((pixels, pixels))}


def system(n_modes: int = 5, pixels: int = 33, pupil: int = 16) -> dict:
    """A /system group of the layout's shapes (values are arbitrary)."""
    x = np.linspace(-2, 2, pixels)
    return {"noll_indices": np.arange(2, 2 + n_modes, dtype=np.int64),
            "separation_lambda_d": np.hypot(*np.meshgrid(x, x)), "x_lambda_d": x, "y_lambda_d": x,
            "modes": np.ones((n_modes, pupil, pupil)), "pupil": np.ones((pupil, pupil)),
            "lyot_stop": np.ones((pupil, pupil)), "pupil_x_m": np.linspace(-1, 1, pupil),
            "pupil_y_m": np.linspace(-1, 1, pupil)}


def good_h5(path: Path, episodes: int = 1) -> Path:
    attrs = {"config_yaml": "seed: 0\n", "seed": 0, "lambda_over_d_mas": 50.0, "system": system()}
    return write_episodes(path, [episode(k) for k in range(episodes)], attrs)


def secret_files(tmp: Path) -> tuple[Path, Path]:
    """The user's own files a received file may point to: a text file and an HDF5 file."""
    (tmp / "secret.txt").write_bytes(SECRET)
    with h5py.File(tmp / "secret.h5", "w") as f:
        f["x"] = np.frombuffer(SECRET, dtype=np.uint8).astype(np.float64)
        f["psf"] = np.frombuffer((SECRET * 8)[:33 * 33 * 8], dtype=np.float64).reshape(33, 33)
    return tmp / "secret.txt", tmp / "secret.h5"


def replace_mean_psf(path: Path, make) -> None:
    """``make(group, name)`` recreates every episode's ``mean_psf`` of the file at ``path``."""
    with h5py.File(path, "r+") as f:
        for group in f["episodes"].values():
            del group["mean_psf"]
            make(group, "mean_psf")


def external_link(target: Path, inner: str = "/psf"):
    return lambda g, name: g.__setitem__(name, h5py.ExternalLink(str(target), inner))


def soft_link(g, name) -> None:
    """A soft link (the layout has none; one to an external link is refused for the external link)."""
    g[name] = h5py.SoftLink("/system/separation_lambda_d")


def virtual(target: Path):
    def make(g, name):
        layout = h5py.VirtualLayout(shape=(33, 33), dtype="f8")
        layout[:] = h5py.VirtualSource(str(target), "psf", shape=(33, 33))
        g.create_virtual_dataset(name, layout)
    return make


def external_storage(target: Path):
    """``mean_psf`` whose raw data are the bytes of ``target`` (HDF5 external storage)."""
    return lambda g, name: g.create_dataset(name, shape=(33, 33), dtype="u1", external=[(str(target), 0, 33 * 33)])


def snapshot(*paths: Path) -> dict[Path, bytes]:
    return {p: p.read_bytes() for p in paths}


def assert_one_line(message: str, *must: str) -> None:
    assert "\n" not in message and message.strip(), message
    assert SECRET[:20].decode() not in message
    for text in must:
        assert text in message, (message, text)


# --------------------------------------------------------------------------------------------
# 1. Self-contained or refused: links, virtual datasets, external storage
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind, expected", [
    ("external-link", "/episodes/000000/mean_psf is an external link to "),
    ("soft-link", "/episodes/000000/mean_psf is a soft link to /system/separation_lambda_d"),
    ("virtual", "dataset /episodes/000000/mean_psf is virtual (its data are in other files)"),
    ("external-storage", "dataset /episodes/000000/mean_psf keeps its data in external files"),
])
def test_a_file_leading_outside_is_refused_in_one_line(tmp_path, kind, expected):
    text, h5 = secret_files(tmp_path)
    make = {"external-link": external_link(h5), "soft-link": soft_link, "virtual": virtual(h5),
            "external-storage": external_storage(text)}[kind]
    path = good_h5(tmp_path / "received.h5")
    replace_mean_psf(path, make)
    before = snapshot(text, h5)
    for read in (read_episodes, read_attrs, read_system, load_episodes,
                 lambda p: read_episodes(p, datasets=["mean_psf"])):
        with pytest.raises(StorageError) as err:
            read(path)
        assert_one_line(str(err.value), str(path), expected)
    assert snapshot(text, h5) == before


def test_an_external_link_to_a_fifo_is_refused_without_opening_it(tmp_path):
    os.mkfifo(tmp_path / "fifo.h5")
    path = good_h5(tmp_path / "received.h5")
    replace_mean_psf(path, external_link(tmp_path / "fifo.h5", "/x"))
    with pytest.raises(StorageError) as err:
        load_episodes(path)
    assert_one_line(str(err.value), "is an external link to", "fifo.h5")


# --------------------------------------------------------------------------------------------
# 2. Declared sizes and dtypes, checked before any data is read
# --------------------------------------------------------------------------------------------
def peak_bytes(call) -> tuple[int, BaseException]:
    """Peak of the Python and numpy allocations (tracemalloc) while ``call()`` raises; (peak, error)."""
    tracemalloc.start()
    try:
        call()
    except BaseException as exc:  # noqa: BLE001 - returned to the test
        error = exc
    else:
        error = AssertionError("not refused")
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return peak, error


def test_a_gzip_bomb_is_refused_before_it_is_inflated(tmp_path):
    """240 MiB of zero frames in 300 kB, every other dataset of the episode consistent with them."""
    path = good_h5(tmp_path / "received.h5")
    frames, n = 60, 1024
    with h5py.File(path, "r+") as f:
        g = f["episodes/000000"]
        for name in list(g):
            del g[name]
        images = g.create_dataset("images", shape=(frames, n, n), dtype="f4", chunks=(1, n, n), compression="gzip",
                                  compression_opts=9, shuffle=True)
        zero = np.zeros((1, n, n), np.float32)
        for t in range(frames):
            images[t:t + 1] = zero
        for name in ("strehl", "reward"):
            g[name] = np.zeros(frames)
        for name in ("dm_coeffs", "ncpa_coeffs"):
            g[name] = np.zeros((frames, 5))
        del f["system/separation_lambda_d"], f["system/x_lambda_d"], f["system/y_lambda_d"]
    size = path.stat().st_size
    assert size < 2 << 20
    for read in (read_episodes, load_episodes):
        peak, err = peak_bytes(lambda: read(path))
        assert isinstance(err, StorageError), err
        assert_one_line(str(err), "/episodes/000000/images, shape (60, 1024, 1024) float32",
                        f"more than a {size}-byte episode file holds")
        assert peak < 16 << 20, peak  # the 240 MiB were never allocated


@pytest.mark.parametrize("where", ["/episodes/000000/huge", "/system/huge", "/system/noll_indices"])
def test_a_declared_dataset_without_data_is_refused(tmp_path, where):
    """(100000, 100000) float64 declared (80 GB of fill value) in a file of some kB."""
    path = good_h5(tmp_path / "received.h5")
    with h5py.File(path, "r+") as f:
        if where in f:
            del f[where]
        f.create_dataset(where, shape=(100000, 100000), dtype="f8", chunks=(1000, 1000))
    for read in (read_episodes, read_system, load_episodes):
        peak, err = peak_bytes(lambda: read(path))
        assert isinstance(err, StorageError), err
        assert_one_line(str(err), f"the largest: {where}, shape (100000, 100000) float64")
        assert peak < 16 << 20, peak


@pytest.mark.parametrize("where, data, expected", [
    ("/episodes/000000/strehl", np.zeros(3, np.float16), "dtype float16, the layout's float32 or float64"),
    ("/episodes/000000/images", np.zeros((3, 33, 33), np.complex64), "dtype complex64"),
    ("/episodes/000000/reward", np.zeros(3, bool), "dtype bool"),
    ("/system/noll_indices", np.arange(5.0), "dtype float64, the layout's integers (int64)"),
    ("/episodes/000000/mean_psf", np.zeros((40, 40)), "shape (40, 40), the file's layout gives it (33, 33) (y, x; "
     "lengths from /episodes/000000/images)"),
    ("/system/modes", np.zeros((6, 16, 16)), "shape (6, 16, 16), the file's layout gives it (5, 16, 16)"),
    ("/episodes/000000/actions", np.zeros((3, 5)), "shape (3, 5), the file's layout gives it (2, 5) (frame, mode; "
     "lengths from /episodes/000000/images, /episodes/000000/dm_coeffs)"),
    ("/episodes/000000/reward", np.array(["a", "b", "c"], dtype=object), "holds variable-length data"),
])
def test_a_dataset_off_the_layout_is_refused(tmp_path, where, data, expected):
    path = good_h5(tmp_path / "received.h5")
    with h5py.File(path, "r+") as f:
        del f[where]
        if data.dtype == object:
            f.create_dataset(where, data=data, dtype=h5py.string_dtype())
        else:
            f[where] = data
    for read in (read_episodes, load_episodes):
        with pytest.raises(StorageError) as err:
            read(path)
        assert_one_line(str(err.value), f"dataset {where} ", expected)


def test_files_of_the_writer_read_as_before(tmp_path):
    """The checks refuse nothing write_episodes writes, and reading returns what was written."""
    eps = [episode(k) for k in range(3)]
    path = good_h5(tmp_path / "good.h5", episodes=3)
    episodes, attrs = read_episodes(path)
    assert attrs["seed"] == 0 and len(episodes) == 3
    for ep, back in zip(eps, episodes):
        for key, value in ep.items():
            np.testing.assert_array_equal(back[key], value)
    sys_back, units = read_system(path)
    for key, value in system().items():
        np.testing.assert_array_equal(sys_back[key], value)
    assert units["images"] == "photons per pixel"
    assert load_episodes(path).data["images"].shape == (3, 3, 33, 33)


# --------------------------------------------------------------------------------------------
# 3. Only regular files are opened
# --------------------------------------------------------------------------------------------
def test_a_fifo_is_refused_at_once(tmp_path):
    from po4ncpa_cli.io.summary import read_summary
    from po4ncpa_cli.io.train_log import read_log_rows

    for name, read in [("episodes_open_loop.h5", read_episodes), ("other.h5", read_attrs), ("x.h5", read_system),
                       ("train_log.csv", read_log_rows), ("summary.json", read_summary),
                       ("plain", lambda p: open_regular(p).read())]:
        os.mkfifo(tmp_path / name)
        with pytest.raises(UserError) as err:
            read(tmp_path / name)
        assert str(err.value) == f"{tmp_path / name}: not a regular file (a FIFO); po4ncpa reads only regular files"
    os.mkfifo(tmp_path / "y.h5")
    with pytest.raises(UserError) as err:  # api: a path that is not a file is taken for an evaluation directory
        load_episodes(tmp_path / "y.h5")
    assert_one_line(str(err.value), "y.h5")
    with pytest.raises(StorageError, match=r"not a regular file \(a directory\)"):
        read_episodes(tmp_path)
    (tmp_path / "real.txt").write_text("x")
    (tmp_path / "link.txt").symlink_to(tmp_path / "real.txt")
    with open_regular(tmp_path / "link.txt", "r") as fh:  # a link to a regular file is read
        assert fh.read() == "x"


# --------------------------------------------------------------------------------------------
# 4. Writes never go through a link out of the folder written
# --------------------------------------------------------------------------------------------
def test_atomic_writes_refuse_links(tmp_path):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "a.txt").write_bytes(SECRET)
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "fits").symlink_to(victim)
    (tmp_path / "eval" / "b.txt").symlink_to(victim / "a.txt")
    for target, link in [(tmp_path / "eval" / "fits" / "a.txt", tmp_path / "eval" / "fits"),
                         (tmp_path / "eval" / "fits" / "new.txt", tmp_path / "eval" / "fits"),
                         (tmp_path / "eval" / "b.txt", tmp_path / "eval" / "b.txt")]:
        with pytest.raises(UserError) as err:
            write_text_atomic(target, "overwritten")
        assert str(err.value) == (f"{link} is a symbolic link; po4ncpa writes {target.name} only into the folder "
                                  "itself, never through a link (replace the link by a real folder or file)")
    with pytest.raises(UserError):
        with atomic_path(tmp_path / "eval" / "fits" / "x" / "deeper.txt", inside=tmp_path / "eval"):
            pass
    assert sorted(os.listdir(victim)) == ["a.txt"] and (victim / "a.txt").read_bytes() == SECRET
    # the folder named itself may be a link (a run directory the user gave through one) ...
    (tmp_path / "named").symlink_to(tmp_path / "eval", target_is_directory=True)
    with atomic_path(tmp_path / "named" / "sub2" / "ok.txt", inside=tmp_path / "named") as tmp:
        tmp.write_text("fine")
    write_text_atomic(tmp_path / "named" / "report.md", "fine", inside=tmp_path / "named")
    with pytest.raises(UserError, match="named is a symbolic link"):
        write_text_atomic(tmp_path / "named" / "report.md", "refused")  # without inside=: the parent is a link
    assert (tmp_path / "eval" / "sub2" / "ok.txt").read_text() == "fine"
    # ... and a stale temporary file that is a link is replaced, not written through
    (tmp_path / "eval" / f"c.txt.tmp-{os.getpid()}").symlink_to(victim / "a.txt")
    write_text_atomic(tmp_path / "eval" / "c.txt", "mine")
    assert (tmp_path / "eval" / "c.txt").read_text() == "mine" and (victim / "a.txt").read_bytes() == SECRET


# --------------------------------------------------------------------------------------------
# The real command: po4ncpa report on a received evaluation
# --------------------------------------------------------------------------------------------
def received_evaluation(tmp: Path) -> Path:
    shutil.copytree(evaluated_template(), tmp / "run")
    (eval_dir,) = (tmp / "run" / "eval").iterdir()
    return eval_dir


def run_report(tmp: Path, capfd) -> tuple[int, str, str]:
    from po4ncpa_cli.cli import main

    argv = sys.argv[:]
    capfd.readouterr()
    try:
        with pytest.raises(SystemExit) as exit_:
            main(["report", f"run={tmp / 'run'}"])
    finally:
        sys.argv = argv
    out = capfd.readouterr()
    return exit_.value.code, out.out, out.err


def no_secret_under(folder: Path) -> None:
    for p in folder.rglob("*"):
        if p.is_file() and not p.is_symlink():
            assert SECRET[:40] not in p.read_bytes(), f"{p} holds the secret's bytes"


@pytest.mark.parametrize("kind", ["external-storage", "external-link", "fifo", "fifo-link", "fits-symlink"])
def test_report_of_a_received_evaluation_refuses_in_one_line(tmp_path, kind, capfd, monkeypatch):
    monkeypatch.chdir(tmp_path)
    eval_dir = received_evaluation(tmp_path)
    text, h5 = secret_files(tmp_path)
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "open_loop_psf.fits").write_bytes(SECRET)
    before = snapshot(text, h5, victim / "open_loop_psf.fits")
    if kind == "fits-symlink":
        shutil.rmtree(eval_dir / "fits", ignore_errors=True)
        (eval_dir / "fits").symlink_to(victim, target_is_directory=True)
    for path in sorted(eval_dir.glob("episodes_*.h5")) if kind != "fits-symlink" else []:
        if kind in ("fifo", "fifo-link"):
            path.unlink()
            os.mkfifo(path if kind == "fifo" else tmp_path / f"{path.stem}.fifo")
            if kind == "fifo-link":
                path.symlink_to(tmp_path / f"{path.stem}.fifo")
        else:
            with h5py.File(path, "r+") as f:
                for group in f["episodes"].values():
                    for name in ("mean_psf", "final_psf"):
                        del group[name]
                        if kind == "external-storage":
                            external_storage(text)(group, name)
                        else:
                            external_link(h5)(group, name)
    code, out, err = run_report(tmp_path, capfd)
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and "Traceback" not in out + err, (code, err[-2000:])
    expected = {"external-storage": "keeps its data in external files", "external-link": "is an external link to",
                "fifo": "not a regular file (a FIFO)", "fifo-link": "not a regular file (a FIFO)",
                "fits-symlink": f"{eval_dir / 'fits'} is a symbolic link"}[kind]
    assert lines[0].startswith("po4ncpa: error: ") and expected in lines[0], lines[0]
    assert SECRET[:20].decode() not in out + err
    no_secret_under(tmp_path / "run")
    assert snapshot(text, h5, victim / "open_loop_psf.fits") == before
    assert os.listdir(victim) == ["open_loop_psf.fits"]
