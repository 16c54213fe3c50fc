"""Atomic commits, kill -9, failures, concurrent runs and locks: real subprocesses."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import REPO, ran

from pipeline.errors import LockTimeout
from pipeline.locks import FileLock


def _wait_for(predicate, timeout=30.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if predicate():
            return True
        time.sleep(0.05)
    return False


def _partial_written(toy):
    return any(toy.store.glob("slow/_tmp/*/partial.bin"))


@pytest.mark.slow
def test_kill_9_mid_stage_leaves_no_version_and_rerun_recovers(toy):
    toy.poke("run", "source")
    proc = toy.spawn("run", "slow", "-s", "slow.sleep_s=30")
    assert _wait_for(lambda: _partial_written(toy)), "the slow stage never started"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    assert toy.versions("slow") == []
    assert list(toy.store.glob("slow/_tmp/*"))  # the debris is there, but is not a version
    versions = toy.poke("versions", "slow")
    assert "no committed version" in versions.stdout

    toy.reset_counter()
    rerun = toy.poke("run", "slow", "-s", "slow.sleep_s=30", env={"TOY_NO_SLEEP": "1"})
    assert ran(rerun) == ["slow"]
    assert len(toy.versions("slow")) == 1
    assert "took over a lock left by a dead process" in rerun.stdout
    assert "removed what an interrupted run left: slow/_tmp/" in rerun.stdout
    assert not list(toy.store.glob("slow/_tmp/*"))


def test_folder_without_manifest_is_not_a_version(toy):
    """What a kill between the rename and the manifest write leaves behind."""
    toy.poke("run", "double")
    [v] = toy.versions("double")
    (toy.store / "double" / v / "manifest.json").unlink()
    assert toy.versions("double") == []
    assert "no committed version" in toy.poke("versions", "double").stdout
    toy.reset_counter()
    out = toy.poke("run", "double")
    assert toy.runs() == ["double"]
    assert "removed what an interrupted run left: double/" + v in out.stdout
    assert toy.versions("double") == [v]


def test_failing_stage_names_itself_and_its_log_and_leaves_no_version(toy):
    proc = toy.poke("run", "slow", "-s", "slow.fail=true", check=False)
    assert proc.returncode == 1
    assert "stage 'slow' failed: ValueError: slow was told to fail" in proc.stderr
    log = Path(proc.stderr.split("(log: ")[1].split(")")[0])
    assert log.is_file() and "Traceback" in log.read_text() and "slow was told to fail" in log.read_text()
    assert toy.versions("slow") == []
    assert toy.versions("source") != []  # what succeeded before stays
    assert not list(toy.store.glob("slow/_tmp/*"))


def test_missing_declared_output_is_a_failure(toy):
    proc = toy.poke("run", "slow", "-s", "slow.write_output=false", check=False)
    assert proc.returncode == 1
    assert "did not write its declared outputs: done (done.txt)" in proc.stderr
    assert toy.versions("slow") == []


def test_downstream_of_a_failure_is_skipped_and_independent_work_is_kept(toy):
    toy.write("toy/after.py", """
        from pipeline import Stage
        def run(ctx):
            ctx.outputs["x"].write_text("x")
        STAGE = Stage(name="after", run=run, inputs={"d": "slow.done"}, outputs=["x"])
    """)
    proc = toy.poke("run", "after", "other", "-s", "slow.fail=true", check=False)
    assert proc.returncode == 1
    assert "skipped" in proc.stdout
    assert toy.versions("other") and toy.versions("after") == []


@pytest.mark.slow
def test_concurrent_runs_on_one_store_run_each_stage_once(toy):
    args = ("run", "slow", "-s", "slow.sleep_s=2")
    a = toy.spawn(*args)
    time.sleep(0.3)
    b = toy.spawn(*args)
    out_a, err_a = a.communicate(timeout=60)
    out_b, err_b = b.communicate(timeout=60)
    assert a.returncode == 0, err_a
    assert b.returncode == 0, err_b
    assert toy.runs().count("slow") == 1
    assert toy.runs().count("source") == 1
    assert len(toy.versions("slow")) == 1
    assert "waiting for lock" in err_a + err_b
    assert "made meanwhile by another run" in out_a + out_b


def test_lock_held_by_live_process_times_out_naming_the_holder(tmp_path):
    lock_path = tmp_path / "x.lock"
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import sys, time; sys.path.insert(0, sys.argv[2]);"
         "from pipeline.locks import FileLock; l = FileLock(sys.argv[1]).acquire();"
         "print('held', flush=True); time.sleep(60)", str(lock_path), str(REPO)],
        stdout=subprocess.PIPE, text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        messages = []
        with pytest.raises(LockTimeout) as exc:
            FileLock(lock_path, timeout_s=0.5, on_wait=messages.append).acquire()
        assert f"pid {holder.pid}" in str(exc.value)
        assert messages and f"pid {holder.pid}" in messages[0]
    finally:
        holder.kill()
        holder.wait()
    # the holder died without releasing: the lock is free and the takeover is reported
    lock = FileLock(lock_path, timeout_s=2).acquire()
    assert lock.took_over is not None and lock.took_over.pid == holder.pid
    lock.release()
    again = FileLock(lock_path, timeout_s=2).acquire()
    assert again.took_over is None  # a clean release leaves no holder record
    again.release()


def test_corrupted_version_is_quarantined_and_recomputed(toy):
    toy.poke("run", "double")
    [v] = toy.versions("double")
    values = toy.store / "double" / v / "scaled" / "values.txt"
    values.chmod(0o644)
    values.write_text("tampered")
    toy.reset_counter()
    proc = toy.poke("run", "double")
    assert "no longer matches its manifest (changed scaled/values.txt)" in proc.stdout
    assert toy.runs() == ["double"]
    assert list((toy.store / "double" / "_corrupt").iterdir())
    assert (toy.store / "double" / v / "scaled" / "values.txt").read_text() != "tampered"


def _children(pid: int) -> list[int]:
    """The process ids whose parent is ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc")
def test_a_worker_ends_when_its_driver_is_killed(toy):
    """`-j 2` runs the stage in a worker process; SIGKILL of the driver alone (no handler runs)
    must not leave the worker computing, nor let it commit a version later."""
    toy.poke("run", "source")
    proc = toy.spawn("run", "slow", "-j", "2", "-s", "slow.sleep_s=20")
    assert _wait_for(lambda: _partial_written(toy)), "the slow stage never started"
    workers = _children(proc.pid)
    assert workers, "no worker process"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    assert _wait_for(lambda: not any(_alive(w) for w in workers), timeout=10), "a worker outlived its driver"
    assert toy.versions("slow") == []
