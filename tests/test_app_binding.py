"""Prediction records: the schema upgrade of an existing database, and a restart between
predict and save (the records live in SQLite, not in the server's memory)."""

from __future__ import annotations

import time

import gradio as gr
import pytest
from app_support import EXAMPLE_VIEWS, make_checkpoint

from grasp_demo.app import handlers as H
from grasp_demo.app import predictions as P
from grasp_demo.app import store as S
from grasp_demo.app.context import AppContext

TOP = "reach:top close:power"


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("w") / "grasp_net.pt")


def test_an_existing_database_gains_the_tables_and_keeps_its_records(tmp_path, monkeypatch,
                                                                    weights) -> None:
    with monkeypatch.context() as m:  # a database made before prediction ids
        m.setattr(S, "MIGRATIONS", S.MIGRATIONS[:4])
        old = S.Store(tmp_path / "d")
        with old.transaction() as con:
            con.execute("INSERT INTO corrections (created, annotator, predicted, corrected, "
                        "accepted_prediction) VALUES (?, 'ann', ?, ?, 0)",
                        (time.time(), "fail", TOP))
    ctx = AppContext.create(tmp_path / "d", weights)
    assert 5 in {r["number"] for r in ctx.store.query("SELECT number FROM migrations")}
    row = dict(zip(H.corrections.COLUMNS, H.list_corrections(ctx)[0]))
    assert row["corrected"] == TOP and row["predicted_prob"] is None
    out = H.predict(ctx, EXAMPLE_VIEWS[:2])
    H.save_correction(ctx, None, EXAMPLE_VIEWS[:2], "", TOP, "ann", "", None, None,
                      out.prediction_id)
    assert H.list_corrections(ctx)[0][-1] == round(out.to_json()["prob"], 4)


def test_a_prediction_survives_a_restart_and_lapses_after_its_time(tmp_path, weights,
                                                                  monkeypatch) -> None:
    out = H.predict(AppContext.create(tmp_path / "d", weights), EXAMPLE_VIEWS[:2])
    restarted = AppContext.create(tmp_path / "d", weights)
    msg = H.save_correction(restarted, None, EXAMPLE_VIEWS[:2], "", TOP, "ann", "", None,
                            None, out.prediction_id)["message"]
    assert msg.startswith("ann ")
    late = H.predict(restarted, EXAMPLE_VIEWS[:1]).prediction_id
    monkeypatch.setattr(P, "TTL_S", -1.0)  # as if a week had passed
    with pytest.raises(gr.Error, match="older than"):
        H.save_correction(restarted, None, EXAMPLE_VIEWS[:1], "", TOP, "ann", "", None, None,
                          late)
    H.predict(restarted, EXAMPLE_VIEWS[:1])  # recording drops the lapsed ones
    assert restarted.store.query("SELECT COUNT(*) FROM predictions")[0][0] == 1
