"""Tethered subprocesses (``grasp_demo.tethered``): how they end with the process that started
them, on Ctrl+C (SIGINT to the whole process group) and on SIGKILL."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from app_support import REPO, running

TESTS = Path(__file__).resolve().parent

# The parent: starts one tethered child that holds a multiprocessing lock (as tqdm makes one in
# every process that draws a bar) and writes a file it removes only in its ``finally``.
PARENT = """
import sys
from grasp_demo.tethered import tethered_process
from test_tethered import hold
if __name__ == "__main__":
    p = tethered_process(hold, args=(sys.argv[1],), daemon=True, name="held")
    p.start()
    print(p.pid, flush=True)
    p.join()
"""


def hold(marker: str) -> None:
    """A child's work: a lock, a half-written file, and a long wait."""
    import multiprocessing

    lock = multiprocessing.get_context("spawn").Lock()
    Path(marker).write_text("working")
    try:
        with lock:
            time.sleep(120)
    finally:
        Path(marker).unlink()



def _start(tmp_path: Path) -> tuple[subprocess.Popen, int, Path]:
    marker = tmp_path / "working"
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), str(TESTS)]))
    proc = subprocess.Popen([sys.executable, str(script), str(marker)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True,  # a group of its own, as in a terminal
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    child = int(proc.stdout.readline())
    end = time.time() + 60
    while not marker.exists() and time.time() < end:
        time.sleep(0.05)
    assert marker.exists(), proc.stderr.read() if proc.poll() is not None else "no start"
    return proc, child, marker


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc (Linux)")
def test_ctrl_c_ends_parent_and_child_quietly_and_the_child_cleans_up(tmp_path) -> None:
    proc, child, marker = _start(tmp_path)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    end = time.time() + 10
    while running(child) and time.time() < end:
        time.sleep(0.05)
    assert not running(child)
    assert not marker.exists()  # the child's finally ran
    # the parent's own KeyboardInterrupt is its business; the child printed nothing
    assert "Process held" not in err and "leaked semaphore" not in err, err


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc (Linux)")
def test_a_killed_parent_takes_its_child_along_quietly(tmp_path) -> None:
    proc, child, marker = _start(tmp_path)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)
    end = time.time() + 10
    while running(child) and time.time() < end:
        time.sleep(0.05)
    try:
        assert not running(child)
    finally:
        if running(child):
            os.kill(child, signal.SIGKILL)
    assert not marker.exists()  # it left through its finally, as when terminated
    err = proc.stderr.read()  # the child and multiprocessing's resource tracker wrote here
    assert "Traceback" not in err and "leaked semaphore" not in err, err
