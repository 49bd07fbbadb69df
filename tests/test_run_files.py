"""The run file against what happens to it outside one clean run (docs/FORMAT.md, "Crash safety"):
a second writer is refused while another process writes it, --overwrite replaces a file whole,
SIGTERM stops a run as Ctrl-C does, a damaged file gets one clear message from every reader, and
an --out that cannot take a run file is refused before any work."""

import os
import signal
import socket
import struct
import subprocess
import sys
import time

import h5py
import numpy as np

from warp_tumbler.cli import main
from warp_tumbler.run_file import open_run, write_flags

REPAIR = "from warp_tumbler.run_file import clear_write_flags; clear_write_flags("


def start_simulate(out, device, duration):
    """A real `warp-tumbler simulate test_tiny` process writing `out`."""
    return subprocess.Popen([sys.executable, "-m", "warp_tumbler.cli", "simulate", "test_tiny", "--device", device,
                             "--out", str(out), "--duration", str(duration), "--quiet"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def wait_for_snapshots(path, count, child, timeout=240.0):
    """Until the live run file holds `count` snapshots (read as any reader would, with swmr=True)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and child.poll() is None:
        try:
            with h5py.File(path, "r", swmr=True) as f:
                if len(f["snapshots/time"]) >= count:
                    return
        except (OSError, KeyError):
            pass  # not created, or not yet in SWMR mode
        time.sleep(0.02)
    raise AssertionError(f"no {count} snapshots in {path}: {child.poll()=}, {child.stderr.read() if child.poll() is not None else ''}")


def test_overwrite_is_refused_while_another_process_writes_the_file(tmp_path, device, capsys):
    """A real run writing its file (test_tiny, 1 s): `--overwrite` onto it is refused, naming the
    writer as `--resume` does, and the run goes on to a complete file of its own, all 51 snapshots.
    The same before the first snapshot, while the writer holds HDF5's lock (a process holding the
    file open for writing, not yet in SWMR mode)."""
    out = tmp_path / "clash.h5"
    child = start_simulate(out, device, 1.0)
    try:
        wait_for_snapshots(out, 1, child)
        assert main(["simulate", "test_tiny", "--device", device, "--out", str(out), "--overwrite", "--quiet"]) == 2
        assert f"process {child.pid} on this host is still writing it" in capsys.readouterr().err
    finally:
        _, err = child.communicate(timeout=240)
    assert child.returncode == 0, err
    with h5py.File(out, "r") as f:
        assert f.attrs["status"] == "complete" and int(f.attrs["pid"]) == child.pid
        assert len(f["snapshots/time"]) == 51

    early = tmp_path / "early.h5"
    holder = subprocess.Popen([sys.executable, "-c", f"import h5py, sys, time\nf = h5py.File({str(early)!r}, 'w')\n"
                               "print('open', flush=True)\nsys.stdin.read()"],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "open"
        assert main(["simulate", "test_tiny", "--device", device, "--out", str(early), "--overwrite", "--quiet"]) == 2
        assert f"process {holder.pid} on this host is still writing it" in capsys.readouterr().err
    finally:
        holder.communicate("")


def test_overwrite_writes_a_new_file_and_renames_it_over_the_old(tmp_path, device):
    """The old file (a killed run's: status "running", its writer gone) is replaced, never written
    into: a second name for it still reads the old run, and no partial file is left beside."""
    out, second_name = tmp_path / "run.h5", tmp_path / "old.h5"
    gone = subprocess.Popen(["true"])
    gone.wait()
    with h5py.File(out, "w") as f:
        f.attrs.update(format="warp-tumbler-run", status="running", pid=np.int64(gone.pid), host=socket.gethostname())
        f["snapshots/time"] = np.arange(3.0)
    os.link(out, second_name)
    assert main(["simulate", "test_tiny", "--device", device, "--out", str(out), "--overwrite", "--duration", "0.02",
                 "--quiet"]) == 0
    with h5py.File(second_name, "r") as old, h5py.File(out, "r") as new:
        assert old.attrs["status"] == "running" and len(old["snapshots/time"]) == 3
        assert new.attrs["status"] == "complete" and len(new["snapshots/time"]) == 2
    assert not os.path.samefile(out, second_name)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.h5", "run.h5", "run.xdmf"]


def test_sigterm_stops_a_run_as_ctrl_c_does(tmp_path, device):
    """SIGTERM (what `timeout`, batch schedulers and container stops send) to a real run after 3
    snapshots: exit 143, the file closed with status "interrupted" (a plain h5py open reads it: no
    write flags left) with its snapshots, the XDMF written beside it."""
    out = tmp_path / "stopped.h5"
    child = start_simulate(out, device, 10.0)
    try:
        wait_for_snapshots(out, 3, child)
    finally:
        child.send_signal(signal.SIGTERM)
        _, err = child.communicate(timeout=240)
    assert child.returncode == 143, err
    assert "terminated (SIGTERM)" in err and "Traceback" not in err
    assert write_flags(out) == 0
    with h5py.File(out, "r") as f:
        assert f.attrs["status"] == "interrupted" and len(f["snapshots/time"]) >= 3
    assert out.with_suffix(".xdmf").is_file()


def damage(path, at: int, length: int = 64):
    with open(path, "r+b") as f:
        f.seek(at)
        f.write(b"\xa5" * length)


def test_every_reader_names_a_damaged_file_and_its_repair(tmp_path, device, capsys):
    """Two kinds of damage to a run file (test_tiny, interrupted: resumable but for the damage): the
    root group's object header overwritten (h5py raises KeyError on every object), and the global
    heap that holds the string attributes (OSError on reading them). analyze, view and --resume each
    exit 2 with one message saying the file is damaged and naming the pure-Python repair; the file
    is left as it was."""
    run = tmp_path / "run.h5"
    assert main(["simulate", "test_tiny", "--device", device, "--out", str(run), "--duration", "0.04", "--quiet"]) == 0
    with h5py.File(run, "a") as f:
        f.attrs["status"] = "interrupted"
    data = run.read_bytes()
    root_header = struct.unpack_from("<Q", data, 36)[0]  # superblock v2/3: the root group's object header address
    heap = data.find(b"GCOL")
    assert root_header > 0 and heap > 0
    readers = [["analyze"], ["view", "--rerun", "save", str(tmp_path / "never.rrd")], ["simulate", "--resume"]]
    try:
        import rerun  # noqa: F401
    except ImportError:
        readers.pop(1)
    for name, at, extra in (("header", root_header, [["view", "--xdmf"]]), ("heap", heap, [])):
        path = tmp_path / f"{name}.h5"
        path.write_bytes(data)
        damage(path, at)
        before = path.read_bytes()
        for reader in readers + extra:
            command = [*reader, str(path)] if reader[0] != "view" else [reader[0], str(path), *reader[1:]]
            assert main([*command, *(["--device", device] if reader[0] == "simulate" else [])]) == 2, command
            err = capsys.readouterr().err
            assert f"{path}: damaged: HDF5 cannot read it" in err and REPAIR in err, (command, err)
            assert err.count("\n") == 1, err
        assert path.read_bytes() == before
        assert not (tmp_path / "never.rrd").exists()


def test_out_that_cannot_take_a_run_file_is_refused_up_front(tmp_path, device, capsys, monkeypatch):
    """--out in a folder that does not exist (created with --mkdir only), and --out naming a folder
    (with --overwrite or not): refused before the scene is built, nothing created."""
    from warp_tumbler import simulation

    def never(*args, **kwargs):
        raise AssertionError("the scene was built")

    folder = tmp_path / "a_folder"
    folder.mkdir()
    deep = tmp_path / "not" / "there" / "run.h5"
    monkeypatch.setattr(simulation.Simulation, "__init__", never)
    for out, options, message in ((deep, [], f"--out {deep}: the folder {deep.parent} does not exist; create it, "
                                                "or pass --mkdir"),
                                  (folder, [], f"--out {folder}: is a folder"),
                                  (folder, ["--overwrite"], f"--out {folder}: is a folder")):
        assert main(["simulate", "test_tiny", "--device", device, "--out", str(out), *options, "--quiet"]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "not").exists() and list(folder.iterdir()) == []
    monkeypatch.undo()
    assert main(["simulate", "test_tiny", "--device", device, "--out", str(deep), "--mkdir", "--duration", "0.02",
                 "--quiet"]) == 0
    with open_run(deep) as f:
        assert f.attrs["status"] == "complete"
