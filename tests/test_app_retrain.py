"""In-app retraining: a tiny real job in its subprocess, failing and cancelled jobs, a job
orphaned by a dead server, the identical-job warning and the promote decision."""

from __future__ import annotations

import json
import time
from pathlib import Path

import gradio as gr
import pytest
from app_support import EXAMPLE_VIEWS, make_checkpoint

from grasp_demo import checkpoint
from grasp_demo.app import admin as A
from grasp_demo.app import handlers as H
from grasp_demo.app.context import AppContext
from grasp_demo.app.promotion import LIKELIER_ROW

TINY = dict(epochs=1, n_generated=6, lr=1e-3)
REGRESSION_N = 40  # a small regression set keeps the tests fast (the app: regression.REGRESSION_N)


def _context(tmp_path, isolate: bool) -> AppContext:
    weights = make_checkpoint(tmp_path / "w" / "grasp_net.pt")
    c = AppContext.create(tmp_path / "data", weights, isolate_jobs=isolate,
                          regression_n=REGRESSION_N)
    for k, seq in enumerate(["reach:top close:power", "reach:side close:power",
                             "reach:top close:pinch"]):
        H.save_correction(c, None, EXAMPLE_VIEWS[k:k + 3], "reach:top fail", seq, "ann", "", 1)
    return c


@pytest.fixture()
def ctx(tmp_path) -> AppContext:
    """Jobs run in the job's thread, so that tests can reach inside them."""
    return _context(tmp_path, isolate=False)


@pytest.fixture()
def isolated(tmp_path) -> AppContext:
    """Jobs run as the app runs them: in a one-thread subprocess."""
    return _context(tmp_path, isolate=True)


def _wait(ctx, timeout=90.0) -> dict:
    end = time.time() + timeout
    while time.time() < end:
        s = A.retrain_status(ctx)
        if not s["running"]:
            return s
        time.sleep(0.2)
    raise AssertionError(f"job still running: {A.retrain_status(ctx)['line']}")


def test_the_warm_up_builds_the_first_jobs_evidence_in_a_subprocess(isolated) -> None:
    ctx = isolated
    proc = ctx.warm_up()
    proc.join(120)
    assert proc.exitcode == 0
    sets = list((ctx.store.data_dir / "scores" / "sets").iterdir())
    assert len(sets) == 1 and sets[0].name.startswith(f"regression_n{REGRESSION_N}_")
    assert len((sets[0] / "manifest.jsonl").read_text().splitlines()) == REGRESSION_N
    scores = list((ctx.store.data_dir / "scores").glob("v1_*.json"))
    assert len(scores) == 1 and len(json.loads(scores[0].read_text())["right"]) == REGRESSION_N
    assert AppContext.create(ctx.store.data_dir, ctx.registry.shipped,
                             isolate_jobs=False).warm_up() is None  # in-thread jobs: nothing


def test_tiny_retrain_registers_a_version_without_changing_the_active_one(isolated) -> None:
    ctx = isolated
    shipped = ctx.registry.shipped.read_bytes()
    out = A.retrain(ctx, None, "admin", **TINY)
    with pytest.raises(gr.Error, match="still running"):  # one job at a time
        A.retrain(ctx, None, "admin", **TINY)
    s = _wait(ctx, timeout=180)
    assert s["state"] == "succeeded", s["line"]
    job = s["job"]
    assert job["id"] == out["job"] and job["progress"]["step"] >= 1
    assert job["progress"]["loss"] is not None and job["progress"]["epoch"] == 1
    res = job["result"]
    assert res["version"] == 2 and res["parent"] == 1
    reg, cor = res["comparison"]["regression"], res["comparison"]["corrections"]
    assert reg["n"] == REGRESSION_N and cor["n"] == 1  # the fixed set, and the 1 of 3 held out
    for pair in (reg, cor):
        assert 0 <= pair["only_old"] + pair["only_new"] <= pair["n"] and 0 < pair["p"] <= 1
    assert res["decision"]["reason"] and isinstance(res["decision"]["promote"], bool)
    assert [r[0] for r in s["comparison"]] == ["regression", "corrections", LIKELIER_ROW]
    assert s["comparison"][0][1] == REGRESSION_N and s["comparison"][2][1] == 1
    likelier = res["likelier"]
    assert likelier["n"] == 1 and likelier["higher_old"] + likelier["higher_new"] <= 1
    assert 0 < likelier["old_p"] <= 1 and 0 < likelier["new_p"] <= 1
    assert ctx.registry.active_id() == 1 and ctx.registry.engine.version == 1
    v2 = ctx.registry.get(2)
    assert v2.parent == 1 and v2.data["corrections_heldout"] and v2.metrics["decision"]
    assert ctx.registry.shipped.read_bytes() == shipped  # version 1 never overwritten
    scores = sorted(p.name for p in (ctx.store.data_dir / "scores").glob("*.json"))
    assert len(scores) == 2 and scores[0].startswith("v1_") and scores[1].startswith("v2_")
    A.promote(ctx, None, "admin", 2, confirm=True)
    assert H.predict(ctx, EXAMPLE_VIEWS[:2]).to_json()["model_version"] == 2
    rows = A.versions_table(ctx)
    assert [r[0] for r in rows] == [1, 2] and rows[1][1] == "yes"


def test_an_identical_job_warns_first_and_runs_when_asked_again(ctx) -> None:
    A.retrain(ctx, None, "admin", **TINY)
    assert _wait(ctx)["state"] == "succeeded"
    with pytest.raises(gr.Error, match="already trained version 2"):
        A.retrain(ctx, None, "admin", **TINY)
    A.retrain(ctx, None, "admin", **{**TINY, "lr": 2e-3})  # other settings: no warning
    assert _wait(ctx)["state"] == "succeeded"
    A.retrain(ctx, None, "admin", **TINY, again=True)
    assert _wait(ctx)["state"] == "succeeded"
    assert [v.id for v in ctx.registry.all()] == [1, 2, 3, 4]


def test_promoting_a_significantly_worse_version_needs_a_confirmation(ctx) -> None:
    A.retrain(ctx, None, "admin", **TINY)
    assert _wait(ctx)["state"] == "succeeded"
    with ctx.store.transaction() as con:  # as a job records a version that forgot
        con.execute("UPDATE versions SET metrics = ? WHERE id = 2", (json.dumps({
            "decision": {"promote": False, "needs_confirm": True,
                         "reason": "regression set: 0.970 -> 0.900"}}),))
    with pytest.raises(gr.Error, match="significantly worse .*promote anyway"):
        A.promote(ctx, None, "admin", 2)
    assert ctx.registry.active_id() == 1
    assert "now answering" in A.promote(ctx, None, "admin", 2, confirm=True)
    assert ctx.registry.active_id() == 2


def test_failed_job_says_why_and_leaves_the_model(ctx, monkeypatch) -> None:
    def boom(*a, **k):
        raise RuntimeError("disk full")
    monkeypatch.setattr(checkpoint, "save_checkpoint", boom)  # fails where fine_tune saves
    A.retrain(ctx, None, "admin", **TINY)
    s = _wait(ctx)
    assert s["state"] == "failed" and "disk full" in s["line"]
    assert "active model was not changed" in s["line"]
    assert ctx.registry.active_id() == 1 and [v.id for v in ctx.registry.all()] == [1]
    assert not list((ctx.store.data_dir / "models").glob("*.pt"))


def test_failure_after_saving_removes_the_new_weights(ctx, monkeypatch) -> None:
    def boom(*a, **k):
        raise OSError("database is locked")
    monkeypatch.setattr(ctx.registry, "register", boom)
    unlink = Path.unlink

    def slow_unlink(self, *a, **k):  # the file must be gone before the job reads as finished
        time.sleep(0.5)
        return unlink(self, *a, **k)
    monkeypatch.setattr(Path, "unlink", slow_unlink)
    A.retrain(ctx, None, "admin", **TINY)
    s = _wait(ctx)
    assert s["state"] == "failed" and "database is locked" in s["line"]
    assert not list((ctx.store.data_dir / "models").glob("*.pt"))


def test_too_few_corrections_is_refused(tmp_path) -> None:
    c = AppContext.create(tmp_path / "d", make_checkpoint(tmp_path / "w.pt"))
    with pytest.raises(gr.Error, match="at least 2 corrections"):
        A.retrain(c, None, "admin", **TINY)


def test_a_job_left_running_by_a_dead_server_is_marked_failed(ctx) -> None:
    with ctx.store.transaction() as con:
        con.execute("INSERT INTO jobs (created, started_by, state, params, owner, heartbeat) "
                    "VALUES (?, 'admin', 'running', '{}', 'other-host:1:0', ?)",
                    (time.time(), time.time()))
    fresh = AppContext.create(ctx.store.data_dir, ctx.registry.shipped)  # a restarted server
    s = A.retrain_status(fresh)
    assert s["state"] == "failed" and "server stopped" in s["line"]
    assert json.loads(json.dumps(s["job"]))["id"] == 1


def test_cancelled_job_registers_nothing(ctx) -> None:
    A.retrain(ctx, None, "admin", epochs=100, n_generated=6, lr=1e-3)
    end = time.time() + 60
    while A.retrain_status(ctx)["job"]["progress"].get("step", 0) < 1 and time.time() < end:
        time.sleep(0.1)
    assert "Asked job 1 to stop" in A.cancel_retrain(ctx, None, "admin")
    s = _wait(ctx)
    assert s["state"] == "cancelled" and "not changed" in s["line"]
    assert [v.id for v in ctx.registry.all()] == [1] and ctx.registry.active_id() == 1


def test_a_restart_removes_what_a_killed_job_left_and_keeps_registered_weights(ctx) -> None:
    A.retrain(ctx, None, "admin", **TINY)
    assert _wait(ctx)["state"] == "succeeded"
    models = ctx.store.data_dir / "models"
    kept = Path(ctx.registry.get(2).path)
    (models / ".v003_1.pt.abcd.tmp").write_bytes(b"half a checkpoint")
    (models / "v003_1.pt").write_bytes(kept.read_bytes())  # complete, never registered
    fresh = AppContext.create(ctx.store.data_dir, ctx.registry.shipped)  # a restarted server
    assert sorted(p.name for p in models.iterdir()) == [kept.name]
    assert [v.id for v in fresh.registry.all()] == [1, 2]
