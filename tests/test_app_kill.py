"""A server killed with SIGKILL while saves are in flight leaves a consistent database that holds
every save it acknowledged; and app.py refuses to listen beyond loopback without auth."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from app_support import EXAMPLE_VIEWS, REPO, free_port, make_checkpoint, running, wait_up
from gradio_client import Client, handle_file


def _children(pid: int) -> set[int]:
    kids = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        kids |= {int(c) for c in (task / "children").read_text().split()}
    return kids


def _spawned(pid: int) -> set[int]:
    """The children that multiprocessing's spawn started (the warm-up), not a short-lived
    helper some import runs (``uname``, ``ldconfig``) nor the resource tracker."""
    kids = set()
    for k in _children(pid):
        try:
            if b"spawn_main" in Path(f"/proc/{k}/cmdline").read_bytes():
                kids.add(k)
        except (FileNotFoundError, ProcessLookupError):
            pass
    return kids



@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads /proc (Linux)")
def test_a_killed_app_takes_its_warm_up_with_it(tmp_path) -> None:
    """The warm-up subprocess (building the regression set, a minute of a core) ends when the
    app that started it is killed, instead of running on for nobody: killed at once, while the
    child still starts up and imports torch (seconds on a slow machine), the moment that a
    watch started by the target itself missed."""
    weights = make_checkpoint(tmp_path / "w" / "grasp_net.pt")
    port = free_port()
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, str(REPO / "app.py"), "--port", str(port),
                             "--data-dir", str(tmp_path / "data"), "--weights", str(weights)],
                            cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    kids: set[int] = set()
    try:
        end = time.time() + 120  # the app starts the warm-up just before it serves
        while not (kids := _spawned(proc.pid)) and time.time() < end and proc.poll() is None:
            time.sleep(0.05)
        if proc.poll() is not None:
            raise AssertionError(f"app.py exited: {proc.stderr.read().decode()[-2000:]}")
        assert kids, "the app started no warm-up subprocess in 120 s"
        assert any(running(k) for k in kids)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        end = time.time() + 10  # the child's imports alone took 14 s on a 2-core EPYC, idle
        while any(running(k) for k in kids) and time.time() < end:
            time.sleep(0.2)
        assert not any(running(k) for k in kids)
    finally:
        if proc.poll() is None:
            proc.kill()
        for k in kids:  # a failed run leaves nothing behind either
            if running(k):
                os.kill(k, signal.SIGKILL)


@pytest.mark.skipif(sys.platform == "win32", reason="SIGKILL is POSIX")
def test_sigkill_mid_save_keeps_every_acknowledged_save(tmp_path) -> None:
    weights = make_checkpoint(tmp_path / "w" / "grasp_net.pt")
    data, port = tmp_path / "data", free_port()
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, str(REPO / "app.py"), "--port", str(port),
                             "--data-dir", str(data), "--weights", str(weights),
                             "--no-warm-up"],
                            cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        url = f"http://127.0.0.1:{port}/"
        wait_up(url, proc)
        acked: list[int] = []
        stop = threading.Event()

        def saver(k: int) -> None:
            c = Client(url, verbose=False)
            i = 0
            while not stop.is_set():
                views = [handle_file(EXAMPLE_VIEWS[(i + k + d) % 6]) for d in (0, 1)]
                try:
                    _, cid = c.predict(views, "reach:top fail", "reach:top close:power",
                                       f"w{k}", f"save {i}", 1, api_name="/save_correction")
                except Exception:  # noqa: BLE001 - the server is gone: this save was not acked
                    return
                acked.append(int(cid))
                i += 1

        threads = [threading.Thread(target=saver, args=(k,), daemon=True) for k in range(4)]
        [t.start() for t in threads]
        end = time.time() + 60
        while len(acked) < 12 and time.time() < end:
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)  # saves are in flight on four clients
        proc.wait(10)
        stop.set()
        [t.join(30) for t in threads]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert len(acked) >= 12
    con = sqlite3.connect(data / "grasp_app.sqlite3")
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    stored = {r[0] for r in con.execute("SELECT id FROM corrections")}
    assert set(acked) <= stored
    for cid in stored:  # every stored correction is whole: its views rows and files exist
        rows = con.execute("SELECT f.path FROM correction_views v JOIN view_files f "
                           "USING (sha256) WHERE v.correction_id = ?", (cid,)).fetchall()
        assert len(rows) == 2 and all((data / p).is_file() for (p,) in rows)


def test_what_a_spawned_child_imports_again_needs_neither_gradio_nor_torch() -> None:
    """spawn imports app.py again in every retraining subprocess, and the tethered target's
    module before the watch starts; app.py also checks its data folder (``app.store``) before
    it builds the page. None of them may pull in Gradio or torch (seconds each)."""
    code = ("import sys, runpy; runpy.run_path('app.py', run_name='__mp_main__'); "
            "import grasp_demo.tethered, grasp_demo.app.store; "
            "print(sorted(m for m in ('gradio', 'torch') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                       env=dict(os.environ, PYTHONPATH=str(REPO)), timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout


def test_refuses_a_network_address_without_auth(capsys) -> None:
    import app
    assert app.main(["--host", "0.0.0.0"]) == 2
    assert "without --auth" in capsys.readouterr().err
    assert app.is_loopback("127.0.0.1") and app.is_loopback("::1") and app.is_loopback("localhost")
    assert not app.is_loopback("192.168.1.5")


def test_auth_file_needs_an_admin(tmp_path: Path) -> None:
    from grasp_demo.app.context import AuthFileError, read_auth_file
    f = tmp_path / "users.txt"
    f.write_text("# users\nann:pw\nboss:secret:admin\n")
    users = read_auth_file(f)
    assert users["boss"].admin and not users["ann"].admin
    f.write_text("ann:pw\n")
    with pytest.raises(AuthFileError, match="no admin"):
        read_auth_file(f)
    f.write_text("ann:pw:king\n")
    with pytest.raises(AuthFileError, match="role 'king'"):
        read_auth_file(f)
