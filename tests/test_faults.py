"""Faults of the machine, not of the input: a full disk, an unwritable or missing place, a file
in the way, a failed rename, an interruption, a killed run; and byte-identical reruns.

Each fault ends a stage with one ``error: PATH: PROBLEM`` line (the operating system's words),
exit 2 (130/143 for SIGINT/SIGTERM), and nothing partial left behind. Real faults are used
where this machine allows: a small tmpfs and a read-only mount (root), RLIMIT_FSIZE (anyone);
an injected OSError otherwise.
"""

from __future__ import annotations

import contextlib
import errno
import filecmp
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from hifihead import artefacts
from hifihead.capture import record3d
from hifihead.capture.camera import Intrinsics
from hifihead.cli import _one_line
from hifihead.errors import Interrupted, OutputError, install_interrupt_handlers, interrupts_deferred

REPO = Path(__file__).resolve().parents[1]
K = Intrinsics(64, 48, fx=60.0, fy=62.0, cx=31.0, cy=24.5)
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "tools"), os.environ.get("PYTHONPATH", "")])}


def tiny_r3d(path: Path, n: int = 6) -> Path:
    """An .r3d of ``n`` 64x48 frames of a noisy plane about 0.5 m away (JPEG colour, 32x24 depth)."""
    rng = np.random.default_rng(0)
    frames = []
    for i in range(n):
        color = rng.integers(0, 255, (K.height, K.width, 3), dtype=np.uint8)
        jpeg = cv2.imencode(".jpg", color)[1].tobytes()
        frames.append((jpeg, (0.5 + 0.01 * rng.random((24, 32))).astype(np.float32)))
    return record3d.write_r3d(path, iter(frames), K.matrix, fps=30, camera_type=1)


def hifihead(*args, **kw) -> subprocess.Popen:
    """Start ``hifihead ARGS`` in a new process (stdout and stderr piped together)."""
    return subprocess.Popen([sys.executable, "-c", "from hifihead.cli import main; main()", *map(str, args)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV, **kw)


def assert_one_error(res, *words: str, code: int = 2) -> str:
    """``res`` (a click Result) failed with one ``error:`` line containing ``words``."""
    lines = res.output.strip().splitlines()
    assert res.exit_code == code, res.output
    assert len(lines) == 1 and lines[0].startswith("error: "), res.output
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


def entries(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


@contextlib.contextmanager
def mounted_tmpfs(where: Path, *options: str):
    """A tmpfs mounted at ``where`` (skips the test where mounting is not allowed)."""
    where.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", ",".join(options), "tmpfs", str(where)],
                       capture_output=True, text=True)
    if r.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", str(where)], check=True)


@contextlib.contextmanager
def file_size_limit(nbytes: int):
    """RLIMIT_FSIZE for this process: a longer write fails with EFBIG (SIGXFSZ ignored), a
    kernel-made write fault that needs no privileges."""
    old_limit = resource.getrlimit(resource.RLIMIT_FSIZE)
    old_handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, old_limit[1]))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, old_limit)
        signal.signal(signal.SIGXFSZ, old_handler)


# --- a full disk ----------------------------------------------------------------------------

@pytest.mark.parametrize("size", ["8k", "48k", "76k"])   # fails at a JPEG, a later frame, the manifest
def test_ingest_on_a_full_disk(run_cli, tmp_path, size):
    src = tiny_r3d(tmp_path / "c.r3d", n=8)
    with mounted_tmpfs(tmp_path / "disk", f"size={size}") as disk:
        line = assert_one_error(run_cli("ingest", src, "--out", disk / "cap"), "No space left on device")
        named = line.split()[1].rstrip(":")
        assert Path(named) == disk / "cap" or Path(named).is_relative_to(disk / "cap"), line
        assert ".tmp" not in line
        assert entries(disk) == []


RNG = np.random.default_rng(1)
NOISE = RNG.random((128, 128, 3)).astype(np.float32)
WRITERS = {   # every artefact writer, each given over 40 KB of incompressible data
    "out.exr": lambda p: artefacts.write_exr(p, NOISE),
    "out.png": lambda p: artefacts.write_image(p, (NOISE * 255).astype(np.uint8)),
    "out.ply": lambda p: artefacts.write_ply(p, NOISE.reshape(-1, 3), colors=(NOISE.reshape(-1, 3) * 255)),
    "out.json": lambda p: artefacts.write_json(p, {"values": NOISE.ravel()[:4000]}),
    "out.npy": lambda p: artefacts.write_npy(p, NOISE),
    "out.npz": lambda p: artefacts.write_npz(p, noise=NOISE),
    "out.glb": lambda p: artefacts.write_bytes(p, NOISE.tobytes()),
    "folder": lambda p: _np_save_in_atomic_dir(p),
}


def _np_save_in_atomic_dir(p: Path) -> None:
    with artefacts.atomic_dir(p) as tmp:
        np.save(tmp / "raw.npy", NOISE)          # a stage's own write: numpy's tofile, no errno


@pytest.mark.parametrize("name", list(WRITERS))
def test_every_writer_reports_a_write_fault(tmp_path, name):
    with file_size_limit(16 << 10), pytest.raises(OutputError) as e:
        WRITERS[name](tmp_path / name)
    assert e.value.path == tmp_path / name
    assert os.strerror(errno.EFBIG) in e.value.problem, e.value
    if name.endswith(".exr"):
        assert "OpenEXR: " in e.value.problem and ".tmp" not in e.value.problem, e.value
    assert entries(tmp_path) == []


@pytest.mark.parametrize("name", list(WRITERS))
def test_every_writer_on_a_full_tmpfs(tmp_path, name):
    with mounted_tmpfs(tmp_path / "disk", "size=16k") as disk, pytest.raises(OutputError) as e:
        WRITERS[name](disk / name)
    assert os.strerror(errno.ENOSPC) in e.value.problem, e.value
    assert entries(disk) == []


def test_injected_enospc_inside_a_folder_names_the_folder(tmp_path):
    out = tmp_path / "new" / "parents" / "out"
    with pytest.raises(OutputError) as e, artefacts.atomic_dir(out) as tmp:
        (tmp / "part").write_bytes(b"x")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    assert str(e.value) == f"{out}: cannot write it: No space left on device"
    assert entries(tmp_path) == []             # the parents it made are gone too


def test_errors_reading_inputs_keep_their_type(tmp_path):
    """An OSError about a file outside the temporary output is not an output fault."""
    with pytest.raises(FileNotFoundError), artefacts.atomic_dir(tmp_path / "out"):
        (tmp_path / "missing-input").read_bytes()
    assert entries(tmp_path) == []


# --- unwritable, missing or blocked places --------------------------------------------------

def test_out_under_proc(run_cli, tmp_path):
    src = tiny_r3d(tmp_path / "c.r3d")
    assert_one_error(run_cli("ingest", src, "--out", "/proc/cap"), "/proc/cap: cannot write it in /proc: ")


def test_out_on_a_read_only_place(run_cli, tmp_path):
    src = tiny_r3d(tmp_path / "c.r3d")
    if os.geteuid() == 0:                      # root writes through chmod: a read-only mount
        with mounted_tmpfs(tmp_path / "ro", "ro") as ro:
            assert_one_error(run_cli("ingest", src, "--out", ro / "cap"), f"{ro / 'cap'}: cannot write it in {ro}: "
                             "Read-only file system")
            assert_one_error(run_cli("ingest", src, "--out", ro / "a" / "cap"), "Read-only file system")
    else:
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o555)
        assert_one_error(run_cli("ingest", src, "--out", ro / "cap"), "Permission denied")
        assert entries(ro) == []


def test_a_file_in_the_way(run_cli, tmp_path):
    src = tiny_r3d(tmp_path / "c.r3d")
    (tmp_path / "afile").write_text("mine")
    assert_one_error(run_cli("ingest", src, "--out", tmp_path / "afile" / "cap"),
                     "afile/cap: cannot write it: ", "afile is a file, not a folder")
    assert_one_error(run_cli("ingest", src, "--out", tmp_path / "afile"), "afile: ", "a file is in the way")
    assert (tmp_path / "afile").read_text() == "mine"
    (tmp_path / "folder").mkdir()
    with pytest.raises(OutputError, match="a folder is in the way"):
        artefacts.write_json(tmp_path / "folder", {"a": 1})
    assert entries(tmp_path) == ["afile", "c.r3d", "folder"]


def test_a_failed_final_rename_keeps_the_previous_output(tmp_path, monkeypatch):
    out = tmp_path / "out"
    with artefacts.atomic_dir(out) as tmp:
        (tmp / "a.txt").write_text("first")
    real_replace = os.replace

    def replace(src, dst):
        if Path(src).name.startswith(".out.") and Path(src).name.endswith(".tmp") and "previous" not in Path(src).name:
            raise OSError(errno.EXDEV, os.strerror(errno.EXDEV), str(src), str(dst))
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OutputError, match="cannot move the finished output into place: Invalid cross-device link"):
        with artefacts.atomic_dir(out) as tmp:
            (tmp / "a.txt").write_text("second")
    assert entries(tmp_path) == ["out"] and (out / "a.txt").read_text() == "first"


def test_stale_temporaries_of_dead_processes_are_removed(tmp_path):
    dead = subprocess.Popen(["true"])
    dead.wait()
    (tmp_path / f".out.{dead.pid}.abcd1234.tmp").mkdir()
    (tmp_path / f".out.{dead.pid}.abcd1234.tmp" / "partial.exr").write_bytes(b"x")
    (tmp_path / f".out.{os.getppid()}.abcd1234.tmp").mkdir()       # a live process's: kept
    (tmp_path / f".out.x.{dead.pid}.abcd1234.tmp").mkdir()         # another target's: kept
    with artefacts.atomic_dir(tmp_path / "out") as tmp:
        (tmp / "a").write_text("a")
    assert entries(tmp_path) == [f".out.{os.getppid()}.abcd1234.tmp", f".out.x.{dead.pid}.abcd1234.tmp", "out"]


def test_an_oserror_with_errno_is_one_line():
    e = PermissionError(errno.EACCES, os.strerror(errno.EACCES), "/some/where")
    assert _one_line(e, None) == "error: /some/where: Permission denied"


# --- interruptions --------------------------------------------------------------------------

def wait_for(pred, timeout: float = 60.0) -> bool:
    t = time.monotonic()
    while time.monotonic() - t < timeout:
        if pred():
            return True
        time.sleep(0.005)
    return False


@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_mid_stage_removes_the_partial_output(tmp_path, sig, code):
    src = tiny_r3d(tmp_path / "c.r3d", n=600)
    out = tmp_path / "cap"
    out.mkdir()
    (out / "capture.json").write_text("the previous run's")  # an earlier output stays as it was
    # as from a terminal: a test run started by `cmd &` in a script inherits SIGINT ignored,
    # which the stage rightly keeps (nohup's convention)
    proc = hifihead("ingest", src, "--out", out, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    writing = lambda: any(len(list(t.glob("depth/*.exr"))) >= 5 for t in tmp_path.glob(".cap.*.tmp"))  # noqa: E731
    assert wait_for(writing), proc.communicate()[0]
    proc.send_signal(sig)
    output = proc.communicate(timeout=60)[0]
    assert proc.returncode == code, output
    assert output.strip().splitlines() == [
        f"interrupted: hifihead ingest stopped by {sig.name}; {out} not written, nothing partial left"]
    assert entries(tmp_path) == ["c.r3d", "cap"] and entries(out) == ["capture.json"]
    assert (out / "capture.json").read_text() == "the previous run's"


def test_a_killed_stage_leaves_nothing_after_the_rerun(run_cli, tmp_path):
    src = tiny_r3d(tmp_path / "c.r3d", n=600)
    proc = hifihead("ingest", src, "--out", tmp_path / "cap")
    assert wait_for(lambda: any(tmp_path.glob(".cap.*.tmp/depth/*.exr"))), proc.communicate()[0]
    proc.kill()
    proc.wait()
    assert any(p.name.startswith(".cap.") for p in tmp_path.iterdir())   # SIGKILL: no cleanup ran
    res = run_cli("ingest", tiny_r3d(tmp_path / "d.r3d"), "--out", tmp_path / "cap")
    assert res.exit_code == 0, res.output
    assert entries(tmp_path) == ["c.r3d", "cap", "d.r3d"]


POOL_SCRIPT = """
import os, signal, sys, threading, time
from hifihead.errors import Interrupted, install_interrupt_handlers
from hifihead.parallel import process_pool
install_interrupt_handlers()
threading.Timer(1.0, os.kill, (os.getpid(), signal.SIGTERM)).start()
try:
    with process_pool(2) as pool:
        list(pool.map(time.sleep, [5.0] * 8))     # 20 s of queued work, 10 s already with the workers
except Interrupted as e:
    sys.exit(128 + e.signum)
"""


def test_an_interrupted_pool_stops_at_once():
    """The workers get the signal too, so the stage does not wait for its queued tasks."""
    t = time.monotonic()
    r = subprocess.run([sys.executable, "-c", POOL_SCRIPT], env=ENV, capture_output=True, text=True, timeout=60)
    assert r.returncode == 143, r.stderr
    assert time.monotonic() - t < 6.0          # 1 s + start-up (2.5 s measured); waiting: over 10 s


def test_interruptions_wait_for_the_end_of_a_deferred_block():
    restore = install_interrupt_handlers()
    try:
        reached = False
        with pytest.raises(Interrupted) as e:
            with interrupts_deferred():
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.05)
                reached = True
        assert reached and e.value.signum == signal.SIGTERM
    finally:
        restore()


# --- byte-identical reruns ------------------------------------------------------------------

def test_exr_headers_carry_no_timestamp(tmp_path):
    import OpenImageIO as oiio

    artefacts.write_exr(tmp_path / "a.exr", NOISE)
    time.sleep(1.1)                            # the header's DateTime has one-second resolution
    artefacts.write_exr(tmp_path / "b.exr", NOISE)
    assert (tmp_path / "a.exr").read_bytes() == (tmp_path / "b.exr").read_bytes()
    inp = oiio.ImageInput.open(str(tmp_path / "a.exr"))
    names = {a.name for a in inp.spec().extra_attribs}
    inp.close()
    assert "DateTime" not in names and not names & {"Software", "HostComputer", "Artist"}, names


@pytest.mark.parametrize("compression", ["none", "rle", "zips", "zip", "piz"])
def test_exr_pixels_read_back_as_written(tmp_path, compression):
    """OpenEXR writes (write_exr), OpenImageIO reads (read_exr): the same pixels, half
    precision rounded as numpy rounds, channels in R, G, B, A order."""
    depth = np.where(NOISE[:, :, 0] > 0.3, NOISE[:, :, 1], 0).astype(np.float32)
    rgba = np.concatenate([NOISE, NOISE[:, :, :1] * 2], axis=2)
    for name, data, half in (("y", depth, False), ("rgb", NOISE * 7e4, True), ("rgba", rgba, False)):
        artefacts.write_exr(tmp_path / f"{name}.exr", data, half=half, compression=compression)
        with np.errstate(over="ignore"):
            want = data.astype(np.float16).astype(np.float32) if half else data
        got = artefacts.read_exr(tmp_path / f"{name}.exr")
        assert got.dtype == np.float32 and np.array_equal(got, want), name
    assert np.isinf(got).sum() == 0 and np.isinf(artefacts.read_exr(tmp_path / "rgb.exr")).any()
    with pytest.raises(ValueError, match="compression"):
        artefacts.write_exr(tmp_path / "x.exr", depth, compression="dwaa")


def test_zip_based_artefacts_are_byte_identical(tmp_path):
    artefacts.write_npz(tmp_path / "a.npz", x=NOISE, y=np.arange(5))
    tiny_r3d(tmp_path / "a.r3d")
    time.sleep(2.1)                            # zip dates have two-second resolution
    artefacts.write_npz(tmp_path / "b.npz", x=NOISE, y=np.arange(5))
    tiny_r3d(tmp_path / "b.r3d")
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    assert (tmp_path / "a.r3d").read_bytes() == (tmp_path / "b.r3d").read_bytes()
    with np.load(tmp_path / "a.npz") as z:
        assert np.array_equal(z["x"], NOISE) and np.array_equal(z["y"], np.arange(5))


def test_ingest_twice_gives_the_same_bytes(run_cli, tmp_path):
    src = tiny_r3d(tmp_path / "c.r3d", n=4)
    assert run_cli("ingest", src, "--out", tmp_path / "cap").exit_code == 0
    shutil.copytree(tmp_path / "cap", tmp_path / "first")
    time.sleep(1.1)
    assert run_cli("ingest", src, "--out", tmp_path / "cap").exit_code == 0   # the rerun replaces it
    files = sorted(str(p.relative_to(tmp_path / "cap")) for p in (tmp_path / "cap").rglob("*") if p.is_file())
    assert len(files) == 1 + 4 + 4                              # manifest, colour, depth
    match, mismatch, errors = filecmp.cmpfiles(tmp_path / "first", tmp_path / "cap", files, shallow=False)
    assert not mismatch and not errors


# --- ./run.sh demo after an interrupted run -------------------------------------------------

@pytest.fixture
def toy_repo(tmp_path):
    """A copy of run.sh with a one-rule Snakefile, a prepared venv (real snakemake, a stub
    hifihead) and the stamp that makes setup a no-op."""
    repo = tmp_path / "repo"
    repo.mkdir()
    for name in ("run.sh", "requirements.lock", "requirements-nodeps.txt", "constraints.txt", "pyproject.toml"):
        shutil.copy(REPO / name, repo / name)
    (repo / "Snakefile").write_text('rule all:\n    output: "done.txt"\n    shell: "echo done > {output}"\n')
    venv = tmp_path / "venv" / "bin"
    venv.mkdir(parents=True)
    snakemake = shutil.which("snakemake", path=str(Path(sys.executable).parent)) or shutil.which("snakemake")
    if snakemake is None:
        pytest.skip("snakemake not installed")
    (venv / "snakemake").symlink_to(snakemake)
    (venv / "hifihead").write_text("#!/bin/sh\nexit 0\n")
    (venv / "hifihead").chmod(0o755)
    want = subprocess.run("cat requirements.lock requirements-nodeps.txt constraints.txt pyproject.toml"
                          " | sha256sum | cut -c1-16", shell=True, cwd=repo, capture_output=True, text=True).stdout
    (venv.parent / ".hifihead-stamp").write_text(want)
    (repo / ".snakemake" / "locks").mkdir(parents=True)
    (repo / ".snakemake" / "locks" / "0.output.lock").write_text(str(repo / "done.txt"))
    return repo, {**os.environ, "HIFIHEAD_VENV": str(venv.parent)}


def test_run_sh_demo_removes_a_stale_lock_and_goes_on(toy_repo, tmp_path):
    repo, env = toy_repo
    if shutil.which("dpkg-query") is None:
        pytest.skip("run.sh's setup checks Debian packages")
    orphan = tmp_path / "hifihead"             # a job the killed run had started, still running
    orphan.write_text("import time\ntime.sleep(60)\n")
    job = subprocess.Popen([sys.executable, str(orphan), "optimize"], cwd=repo)
    try:
        r = subprocess.run(["./run.sh", "demo", "--quiet"], cwd=repo, env=env, capture_output=True, text=True,
                           timeout=120)
    finally:
        job.kill()
        job.wait()
    assert r.returncode == 0, r.stderr
    assert "left Snakemake's lock" in r.stderr and "snakemake --unlock" in r.stderr
    assert f"still running (pid {job.pid})" in r.stderr
    assert (repo / "done.txt").read_text() == "done\n"


def test_run_sh_demo_stops_while_snakemake_runs_here(toy_repo, tmp_path):
    repo, env = toy_repo
    if shutil.which("dpkg-query") is None:
        pytest.skip("run.sh's setup checks Debian packages")
    fake = tmp_path / "snakemake"              # a process that looks like snakemake, in the repo
    fake.write_text("import time\ntime.sleep(60)\n")
    live = subprocess.Popen([sys.executable, str(fake)], cwd=repo)
    try:
        r = subprocess.run(["./run.sh", "demo"], cwd=repo, env=env, capture_output=True, text=True, timeout=120)
    finally:
        live.kill()
        live.wait()
    assert r.returncode == 1, r.stderr
    assert f"snakemake is already running in {repo} (pid {live.pid})" in r.stderr
    assert (repo / ".snakemake" / "locks" / "0.output.lock").exists() and not (repo / "done.txt").exists()
