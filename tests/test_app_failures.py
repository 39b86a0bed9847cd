"""Failures that say what happened: a full or read-only data folder, truncated PNGs, bad values
sent to every endpoint, and starting on IPv6 loopback.

A real full disk is a small tmpfs and a real read-only folder a read-only bind mount, both made
in a user namespace (``unshare -rm``) so that they bind root too; where that is unavailable the
tests fall back to ``chmod`` (which binds any user but root) or are skipped, saying why. The
store-level cases also run everywhere by making SQLite answer as it does on a full disk.
"""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import subprocess
import sys
import textwrap
import time
import urllib.request
from pathlib import Path

import gradio as gr
import pytest
from app_support import EXAMPLE_VIEWS, REPO, free_port, launch, make_checkpoint, write
from gradio_client import Client, handle_file
from png_support import png_bytes

from grasp_demo.app import admin as A
from grasp_demo.app import handlers as H
from grasp_demo.app import images as I
from grasp_demo.app.context import AppContext
from grasp_demo.app.store import DataFolderFull, DataFolderReadOnly, Store

TOP = "reach:top close:power"


def _namespaces_work() -> bool:
    if shutil.which("unshare") is None or sys.platform != "linux":
        return False
    return subprocess.run(["unshare", "-rm", "true"], capture_output=True).returncode == 0


NAMESPACES = _namespaces_work()


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("w") / "grasp_net.pt")


@pytest.fixture()
def ctx(tmp_path, weights) -> AppContext:
    return AppContext.create(tmp_path / "data", weights)


# --------------------------------------------------------------------------- a full disk


class _Refusing(sqlite3.Connection):
    """A connection that fails every write as SQLite does on a full (or read-only) disk."""

    error = "database or disk is full"

    def execute(self, sql, *args):
        if sql.split()[0].upper() in ("INSERT", "UPDATE", "DELETE", "COMMIT", "REPLACE"):
            raise sqlite3.OperationalError(self.error)
        return super().execute(sql, *args)

    def executemany(self, sql, *args):
        raise sqlite3.OperationalError(self.error)


@pytest.fixture()
def refusing(monkeypatch):
    """Make every new store connection refuse writes with ``refusing(error)``."""
    real = sqlite3.connect

    def start(error: str) -> None:
        _Refusing.error = error
        monkeypatch.setattr(sqlite3, "connect",
                            lambda *a, **k: real(*a, **{**k, "factory": _Refusing}))
    return start


@pytest.mark.parametrize("error,word,cls", [
    ("database or disk is full", "is full", DataFolderFull),
    ("attempt to write a readonly database", "is read-only", DataFolderReadOnly)])
def test_a_full_or_read_only_store_says_so_and_keeps_reading(ctx, refusing, error, word,
                                                             cls) -> None:
    first = H.save_correction(ctx, None, EXAMPLE_VIEWS, "reach:top fail", TOP, "ann", "", 1)
    refusing(error)
    out = H.predict(ctx, EXAMPLE_VIEWS)  # predictions keep working
    assert out.to_json()["sequence"] and out.prediction_id
    folder = str(ctx.store.data_dir)
    saves = [lambda: H.save_correction(ctx, None, EXAMPLE_VIEWS, "", TOP, "ann", "", None,
                                       None, out.prediction_id),
             lambda: H.save_correction(ctx, None, EXAMPLE_VIEWS[:2], "reach:top fail", TOP,
                                       "ann", "", 1),
             lambda: H.review(ctx, None, "bob", first["id"], "accepted"),
             lambda: H.delete(ctx, None, "ann", first["id"]),
             lambda: H.export(ctx, None, "ann", "rep", H.filters()),
             lambda: A.promote(ctx, None, "ann", 1)]
    for fn in saves:
        with pytest.raises(gr.Error) as err:
            fn()
        assert f"the data folder {folder} {word}" in err.value.message, err.value.message
    with pytest.raises(cls):
        with ctx.store.transaction() as con:
            con.execute("INSERT INTO settings (key, value) VALUES ('k', '1')")
    assert [r[0] for r in H.list_corrections(ctx)] == [first["id"]]  # reading works
    assert A.retrain_status(ctx)["state"] == "none" and A.versions_table(ctx)
    assert H.visualize(ctx, EXAMPLE_VIEWS, out.predicted)["shares"]


FULL_DISK_SCRIPT = textwrap.dedent("""
    import json, os, sys
    sys.path[:0] = [{repo!r}, {tests!r}]
    from app_support import EXAMPLE_VIEWS
    from grasp_demo.app import admin as A, handlers as H
    from grasp_demo.app.context import AppContext
    import gradio as gr
    TOP = "reach:top close:power"
    ctx = AppContext.create({data!r}, {weights!r})
    first = H.save_correction(ctx, None, EXAMPLE_VIEWS, "reach:top fail", TOP, "ann", "", 1)
    fd = os.open(os.path.join({data!r}, "filler"), os.O_WRONLY | os.O_CREAT)
    try:  # fill the disk to the last byte
        while True:
            os.write(fd, b"x" * 512)
    except OSError:
        os.close(fd)
    out = {{}}
    def attempt(name, fn):
        try:
            fn()
            out[name] = "ok"
        except gr.Error as exc:
            out[name] = exc.message
        except Exception as exc:
            out[name] = "RAW " + type(exc).__name__ + ": " + str(exc)
    views = [EXAMPLE_VIEWS[5], EXAMPLE_VIEWS[4]]  # new bytes: the save must write files
    attempt("save", lambda: H.save_correction(ctx, None, views, "reach:top fail", TOP, "bob",
                                              "", 1))
    attempt("predict", lambda: H.predict(ctx, EXAMPLE_VIEWS))
    attempt("list", lambda: H.list_corrections(ctx))
    attempt("status", lambda: A.retrain_status(ctx))
    attempt("sessions", lambda: A.session_choices(ctx))
    fresh = AppContext.create({data!r}, {weights!r})  # a restart on the full disk
    attempt("restart list", lambda: H.list_corrections(fresh))
    out["rows"] = len(H.list_corrections(ctx))
    print(json.dumps(out))
""")


@pytest.mark.skipif(not NAMESPACES, reason="needs user namespaces (unshare -rm) to mount a "
                                           "small tmpfs as a really full disk")
def test_a_really_full_disk_refuses_saves_by_name_and_keeps_predicting(tmp_path,
                                                                        weights) -> None:
    data = tmp_path / "disk"
    data.mkdir()
    script = FULL_DISK_SCRIPT.format(repo=str(REPO), tests=str(REPO / "tests"),
                                     data=str(data), weights=str(weights))
    (tmp_path / "full.py").write_text(script)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    run = subprocess.run(["unshare", "-rm", "sh", "-c",
                          f"mount -t tmpfs -o size=3m tmpfs {data} && "
                          f"exec {sys.executable} {tmp_path / 'full.py'}"],
                         capture_output=True, text=True, env=env, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["save"].startswith(f"the data folder {data} is full"), out
    assert out["predict"] == out["list"] == out["status"] == out["sessions"] == "ok", out
    assert out["restart list"] == "ok" and out["rows"] == 1, out


# --------------------------------------------------------------------------- read-only at start


def _start(data: Path, weights: Path, wrap: list[str] | None = None) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(REPO / "app.py"), "--data-dir", str(data), "--weights",
           str(weights), "--port", str(free_port()), "--no-warm-up"]
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    if wrap:  # the last word of ``wrap`` is a shell script that the command completes
        cmd = [*wrap[:-1], wrap[-1] + " " + " ".join(f"'{c}'" for c in cmd)]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120, cwd=REPO)


@pytest.mark.parametrize("fresh", [True, False])
def test_starting_on_a_read_only_data_folder_exits_2_with_one_line(tmp_path, weights,
                                                                   fresh) -> None:
    data = tmp_path / "data"
    data.mkdir()
    if not fresh:
        AppContext.create(data, weights)  # a data folder in use, made read-only later
    if NAMESPACES:
        wrap = ["unshare", "-rm", "sh", "-c", f"mount --bind -o ro {data} {data} && exec"]
    elif os.geteuid() != 0:
        wrap = None
        data.chmod(0o555)
    else:
        pytest.skip("root ignores chmod and user namespaces are unavailable: no honest way to "
                    "make a read-only folder here")
    t0 = time.perf_counter()
    try:
        run = _start(data, weights, wrap)
    finally:
        data.chmod(0o755)
    lines = run.stderr.strip().splitlines()
    assert run.returncode == 2, run.stderr[-2000:]
    assert len(lines) == 1 and "read-only" in lines[0] and str(data) in lines[0], lines
    assert time.perf_counter() - t0 < 60


def test_check_writable_accepts_a_writable_folder(tmp_path) -> None:
    Store.check_writable(tmp_path / "new")
    assert (tmp_path / "new").is_dir() and list((tmp_path / "new").iterdir()) == []


# --------------------------------------------------------------------------- truncated PNGs


@pytest.mark.parametrize("args", [dict(width=128, height=128, rows=64),
                                  dict(width=6300, height=6300, rows=10),
                                  dict(width=64, height=64, rows=63, colour=2),
                                  dict(width=64, height=64, rows=20, interlace=True)])
def test_pngs_with_missing_rows_are_refused(tmp_path, args) -> None:
    path = write(tmp_path / "short.png", png_bytes(**args))
    t0 = time.perf_counter()
    with pytest.raises(I.UploadError, match="ends early"):
        I.read_view(path)
    assert time.perf_counter() - t0 < 1.0


@pytest.mark.parametrize("args", [dict(width=128, height=96), dict(width=33, height=17,
                                                                   colour=2, depth=16),
                                  dict(width=37, height=29, interlace=True),
                                  dict(width=37, height=29, interlace=True, colour=6)])
def test_complete_pngs_are_accepted(tmp_path, args) -> None:
    v = I.read_view(write(tmp_path / "full.png", png_bytes(value=200, **args)))
    assert v.gray.shape == (args["height"], args["width"]) and v.gray.min() > 150


def test_truncated_pngs_are_refused_through_the_server(ctx, tmp_path) -> None:
    path = write(tmp_path / "half.png", png_bytes(128, 128, rows=64))
    with pytest.raises(gr.Error, match="ends early"):
        H.save_correction(ctx, None, [path], "reach:top fail", TOP, "ann", "", 1)
    assert ctx.store.query("SELECT COUNT(*) FROM view_files")[0][0] == 0


# --------------------------------------------------------------------------- bad values


@pytest.fixture(scope="module")
def server(tmp_path_factory, weights):
    url, demo = launch("failures", tmp_path_factory.mktemp("failures") / "data", weights)
    return url, demo


def call(url: str, api_name: str, data: list) -> str | None:
    """Call an endpoint as any HTTP client may (no gradio_client, which would upload a local
    file it is given); None when it succeeds, else the error message (an empty string when
    the server sent none)."""
    import httpx
    with httpx.Client(base_url=url, timeout=120) as c:
        r = c.post(f"gradio_api/call/{api_name.strip('/')}", json={"data": data})
        if r.status_code != 200:
            return r.text
        stream = c.get(f"gradio_api/call/{api_name.strip('/')}/{r.json()['event_id']}").text
    kind, body = None, None
    for line in stream.splitlines():
        if line.startswith("event:"):
            kind = line.split(":", 1)[1].strip()
        elif line.startswith("data:"):
            body = line.split(":", 1)[1].strip()
    if kind == "complete":
        return None
    got = json.loads(body) if body else None
    return (got.get("error") if isinstance(got, dict) else got) or ""


PASSWD = [{"path": "/etc/passwd", "meta": {"_type": "gradio.FileData"}}]
BAD = {"Number": "abc", "Slider": "abc", "Checkbox": "abc", "Dropdown": "no such choice",
       "Textbox": "x\u202e\x07", "File": PASSWD, "Dataframe": "abc"}


def _endpoints(demo) -> dict[str, list]:
    """Every endpoint a client can call, with the components its data fills."""
    return {fn.api_name: [b for b in fn.inputs if not getattr(b, "skip_api", False)]
            for fn in demo.fns.values()
            if fn.api_name and fn.api_visibility != "private" and fn.fn is not None}


@pytest.mark.parametrize("kind", ["bad of their type", "wrong type"])
def test_bad_values_to_every_endpoint_get_a_message(server, kind) -> None:
    url, demo = server
    endpoints = _endpoints(demo)
    silent = {}
    for name, inputs in endpoints.items():
        data = [BAD.get(type(b).__name__, "abc") if kind == "bad of their type" else
                {"no": "such value"} for b in inputs]
        msg = call(url, name, data)
        if msg is not None and not msg.strip():
            silent[name] = data
    assert len(endpoints) > 40 and silent == {}


def test_the_bad_values_of_the_issue_each_get_their_message(server) -> None:
    url, ctx = server[0], server[1].grasp_ctx
    c = Client(url, verbose=False)
    views = c.predict([handle_file(p) for p in EXAMPLE_VIEWS], api_name="/preview")
    assert len(views) == 6
    uploaded = [handle_file(p) for p in EXAMPLE_VIEWS]

    def save(version, who="ann", predicted="reach:top fail"):
        return lambda: c.predict(uploaded, predicted, TOP, who, "", version,
                                 api_name="/save_correction")

    def message(fn) -> str:
        try:
            fn()
        except Exception as exc:  # the client raises the server's message
            return str(exc)
        return "(no refusal)"
    before = ctx.store.query("SELECT COUNT(*) FROM corrections")[0][0]
    for version, words in (("abc", "not a number"), (1e30, "out of range"),
                           (999, "no model version 999"), (-5, "out of range")):
        assert words in message(save(version)), version
    assert ctx.store.query("SELECT COUNT(*) FROM corrections")[0][0] == before
    for api_name, args in (("predict", [PASSWD, 3, 3]), ("preview", [PASSWD]),
                           ("predict", ["/etc/passwd", 3, 3]),
                           ("save_correction", [PASSWD, "fail", TOP, "ann", "", 1, ""]),
                           ("visualize", [[{"path": "http://example.com/x.png",
                                            "meta": {"_type": "gradio.FileData"}}], TOP])):
        got = call(url, api_name, args) or ""
        assert "not a file uploaded to this server" in got, (api_name, got)
    got = call(url, "edit_step", ["reach:top fail", "replace", 0, "reach:top"]) or ""
    assert got == "Step: 0 is out of range; give a number 1 or more", got
    got = message(lambda: c.predict(uploaded, 99, 3, api_name="/predict"))
    assert "Beam width: 99 is out of range; give a number from 1 to 8" in got, got
    assert "out of range" in (call(url, "list_corrections",
                                   ["", "99999999999999999999999", "", ""]) or "")
    assert "no parent" in (call(url, "rollback", ["ann", ""]) or "")
    assert "predicted sequence" in message(save(1, predicted="reach:nowhere"))
    for name in ("bad\u202ename", "bell\x07", "zero\u200bwidth"):
        assert "invisible or control" in message(save(1, who=name)), name
    H.save_correction(ctx, None, EXAMPLE_VIEWS, "reach:top fail", TOP, "ann", "", 1)
    own = ctx.store.data_dir / "exports" / "ann"
    own.mkdir(parents=True, exist_ok=True)
    (own / "taken.csv").write_text("someone's file")
    got = message(lambda: c.predict("ann", "taken", "", "", "", "", api_name="/export"))
    assert "'taken' is taken" in got, got


# --------------------------------------------------------------------------- IPv6 loopback


def _ipv6_loopback() -> bool:
    import socket
    try:
        with socket.socket(socket.AF_INET6) as s:
            s.bind(("::1", 0))
        return True
    except OSError:
        return False


@pytest.mark.skipif(not _ipv6_loopback(), reason="this machine has no IPv6 loopback")
def test_the_app_starts_on_ipv6_loopback(tmp_path, weights) -> None:
    import app
    assert app.server_name("::1") == "[::1]" and app.server_name("[::1]") == "[::1]"
    assert app.server_name("127.0.0.1") == "127.0.0.1" and app.is_loopback("[::1]")
    port = free_port()
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, str(REPO / "app.py"), "--host", "::1", "--port",
                             str(port), "--data-dir", str(tmp_path / "data"), "--weights",
                             str(weights), "--no-warm-up"], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    try:
        end, status = time.time() + 120, None
        while time.time() < end and status is None:
            if proc.poll() is not None:
                raise AssertionError(proc.stderr.read().decode()[-2000:])
            try:
                status = urllib.request.urlopen(f"http://[::1]:{port}/", timeout=2).status
            except OSError:
                time.sleep(0.3)
        assert status == 200
    finally:
        proc.terminate()
        proc.wait(30)
