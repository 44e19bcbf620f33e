"""The workdir lock: a second process is refused, a dead holder's lock is taken over."""

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap

import pytest

from vtjax.run import lock
from vtjax.run.lock import LockError, WorkdirLock

HOLD = """
import os, sys, time
from vtjax.run.lock import WorkdirLock
WorkdirLock(sys.argv[1]).acquire()
if sys.argv[2] == "fork":  # the child inherits the locked file; the parent then ends
    child = os.fork()
    if child == 0:  # lets go of the parent's output, so the parent's reader sees it end
        quiet = os.open(os.devnull, os.O_RDWR)
        os.dup2(quiet, 1)
        os.dup2(quiet, 2)
        time.sleep(120)
        os._exit(0)
    print(child, flush=True)
    os._exit(0)
print("held", flush=True)
time.sleep(120)
"""

TRY = """
import sys
from vtjax.run.lock import LockError, WorkdirLock
try:
    WorkdirLock(sys.argv[1]).acquire()
except LockError as error:
    print(error)
    sys.exit(3)
"""


def python(script: str, *args):
    return [sys.executable, "-c", textwrap.dedent(script), *map(str, args)]


@pytest.fixture
def holder(tmp_path):
    """A subprocess holding the lock of `tmp_path / "run"` until killed."""
    process = subprocess.Popen(
        python(HOLD, tmp_path / "run", "hold"), stdout=subprocess.PIPE, text=True
    )
    assert process.stdout.readline().strip() == "held"
    yield process
    process.kill()
    process.wait()


def test_a_second_process_is_refused_with_the_holders_pid_and_host(tmp_path, holder):
    result = subprocess.run(
        python(TRY, tmp_path / "run"), capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 3, result.stderr
    assert f"pid {holder.pid} on host {socket.gethostname()}" in result.stdout
    assert "another --workdir" in result.stdout and "Traceback" not in result.stderr
    with pytest.raises(LockError, match=f"pid {holder.pid} "):
        WorkdirLock(tmp_path / "run").acquire()


def test_the_lock_file_names_its_holder(tmp_path, holder):
    content = json.loads((tmp_path / "run" / lock.LOCK_FILE).read_text())
    assert content["pid"] == holder.pid and content["host"] == socket.gethostname()
    assert content["started"] and lock.holder(tmp_path / "run") == content


def test_the_lock_of_a_killed_process_is_taken_over_with_a_warning(tmp_path, holder, capsys):
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    assert json.loads((tmp_path / "run" / lock.LOCK_FILE).read_text())["pid"] == holder.pid
    with WorkdirLock(tmp_path / "run"):
        assert lock.holder(tmp_path / "run")["pid"] == os.getpid()
    err = capsys.readouterr().err
    assert "stale lock" in err and f"pid {holder.pid} " in err


def test_a_dead_holder_whose_child_keeps_the_file_locked_is_taken_over(tmp_path, capsys):
    run = tmp_path / "run"
    parent = subprocess.run(python(HOLD, run, "fork"), capture_output=True, text=True, timeout=60)
    child = int(parent.stdout.strip())
    try:
        dead = lock.holder(run)["pid"]
        assert dead != child
        with WorkdirLock(run):
            assert lock.holder(run)["pid"] == os.getpid()
        assert f"pid {dead} " in capsys.readouterr().err
    finally:
        os.kill(child, signal.SIGKILL)


def test_re_entry_in_one_process_shares_the_hold_until_the_last_release(tmp_path):
    run = tmp_path / "run"
    outer, inner = WorkdirLock(run), WorkdirLock(run)
    outer.acquire()
    with inner:
        assert lock.holder(run)["pid"] == os.getpid()
    refused = subprocess.run(python(TRY, run), capture_output=True, text=True, timeout=60)
    assert refused.returncode == 3 and f"pid {os.getpid()} " in refused.stdout
    outer.release()
    free = subprocess.run(python(TRY, run), capture_output=True, text=True, timeout=60)
    assert free.returncode == 0, free.stdout


def test_release_removes_the_lock_and_only_what_acquire_made(tmp_path):
    fresh = tmp_path / "fresh"
    with WorkdirLock(fresh):
        assert (fresh / lock.LOCK_FILE).is_file()
    assert not fresh.exists()
    used = tmp_path / "used"
    with WorkdirLock(used):
        (used / "metrics.jsonl").write_text("{}\n")
    assert sorted(p.name for p in used.iterdir()) == ["metrics.jsonl"]
    existing = tmp_path / "existing"
    existing.mkdir()
    with WorkdirLock(existing):
        pass
    assert existing.is_dir() and not any(existing.iterdir())


def test_a_workdir_that_is_a_file_is_a_lock_error(tmp_path):
    (tmp_path / "run").write_text("a file")
    with pytest.raises(LockError, match="is a file: choose another --workdir"):
        WorkdirLock(tmp_path / "run").acquire()
    assert (tmp_path / "run").read_text() == "a file"
