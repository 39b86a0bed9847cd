"""End to end through the official client against the app started in-process."""

from __future__ import annotations

import sqlite3
import threading
import time
from pathlib import Path

import pytest
from app_support import EXAMPLE_VIEWS, image_bytes, launch, make_checkpoint, write
from gradio_client import Client, handle_file
from PIL import Image

from grasp_demo.app.context import User
from grasp_demo.app.promotion import LIKELIER_ROW
from grasp_demo.data.dataset_io import read_manifest

TOP = "reach:top close:power"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    weights = make_checkpoint(root / "w" / "grasp_net.pt")
    url, demo = launch("e2e", root / "data", weights)
    return url, demo, root / "data"


@pytest.fixture(scope="module")
def client(server) -> Client:
    return Client(server[0], verbose=False)


def files(paths):
    return [handle_file(p) for p in paths]


def predict(client, paths=EXAMPLE_VIEWS):
    return client.predict(files(paths), 3, 3, api_name="/predict")


def save(client, who, corrected=TOP, paths=EXAMPLE_VIEWS, predicted="reach:top fail"):
    return client.predict(files(paths), predicted, corrected, who, "", 1,
                          api_name="/save_correction")


def test_every_required_endpoint_exists(client) -> None:
    api = client.view_api(print_info=False, return_format="dict")["named_endpoints"]
    for name in ("predict", "save_correction", "list_corrections", "export", "retrain",
                 "retrain_status", "promote", "rollback", "explain", "visualize", "next_item",
                 "undo", "delete_correction", "review_accept", "review_reject", "import_session"):
        assert f"/{name}" in api


def test_the_running_queue_polls_at_the_apps_rate_and_still_serves(client, server) -> None:
    """Gradio's queue would look for work every 1 ms (14 % of a core, idle); the app's is set
    by ``queued`` on the running server, and events still go through it."""
    from grasp_demo.app.ui import CONCURRENCY_LIMIT, PROGRESS_POLL_S, QUEUE_POLL_S
    queue = server[1]._queue
    assert (queue.sleep_when_free, queue.progress_update_sleep_when_free) == \
        (QUEUE_POLL_S, PROGRESS_POLL_S)
    assert queue.default_concurrency_limit == CONCURRENCY_LIMIT == 4
    for _ in range(3):  # events queued one after another each start and finish
        assert len(client.predict("edge", api_name="/load_example")) == 6


def test_predict_through_the_client(client) -> None:
    out = predict(client)
    result, info, steps, alts, markov, predicted, corrected, version = out[:8]
    assert result["views"] == 6 and result["model_version"] == 1
    assert [r[1] for r in steps["data"]][:-1] == result["sequence"]
    assert len(alts["data"]) == 3 and "baseline" in markov
    assert predicted == corrected == " ".join(result["sequence"]) and version == 1
    pseudo, saliency, share = client.predict(files(EXAMPLE_VIEWS), predicted,
                                             api_name="/visualize")
    for path in (pseudo, saliency):  # one picture of all six views per panel
        with Image.open(path) as img:
            assert img.mode == "RGB" and img.size[0] >= 3 * 256 and img.size[1] >= 2 * 256
    rows = share["value"]["data"]  # the leave-one-out bar plot: one bar per view
    assert [r[0] for r in rows] == [f"view {k}" for k in range(1, 7)]
    assert all(isinstance(r[1], float) for r in rows) and "left out" in share["title"]
    expl = client.predict(files(EXAMPLE_VIEWS), predicted, f"1. {result['sequence'][0]}",
                          api_name="/explain")
    with Image.open(expl[0]) as img:
        assert img.size[0] >= 3 * 256


def test_example_sets_load_by_name(client) -> None:
    paths = client.predict("edge", api_name="/load_example")
    assert len(paths) == 6
    with pytest.raises(Exception, match="no example set"):
        client.predict("../etc", api_name="/load_example")


def test_bad_uploads_are_refused_with_a_message(client, server, tmp_path) -> None:
    bad = {
        "no views": [],
        "not an image": [write(tmp_path / "n.png", b"plain text, not an image")],
        "truncated": [write(tmp_path / "t.png", image_bytes(size=(200, 200))[:400])],
        "13 views is too many": EXAMPLE_VIEWS * 2 + EXAMPLE_VIEWS[:1],
    }
    gif = tmp_path / "a.gif"
    Image.new("L", (16, 16)).save(gif, save_all=True, append_images=[Image.new("L", (16, 16), 9)])
    bad["not accepted"] = [str(gif)]
    db = server[2] / "grasp_app.sqlite3"
    before = sqlite3.connect(db).execute("SELECT COUNT(*) FROM corrections").fetchone()[0]
    for message, paths in bad.items():
        with pytest.raises(Exception, match=message):
            predict(client, paths)
        with pytest.raises(Exception, match=message):
            save(client, "ann", paths=paths)
    after = sqlite3.connect(db).execute("SELECT COUNT(*) FROM corrections").fetchone()[0]
    assert after == before


def test_save_list_export(client, server) -> None:
    msg, cid = save(client, "carol")
    assert msg == f"carol saved a correction as record {cid}."
    table = client.predict("carol", "", "", "", api_name="/list_corrections")
    assert [r[0] for r in table["data"]] == [cid] and table["data"][0][5] == TOP
    paths, message = client.predict("carol", "carol-only", "carol", "", "", "",
                                    api_name="/export")
    assert "Exported 1 correction" in message
    folder = server[2] / "exports" / "carol" / "carol-only"  # each user's exports apart
    assert [r.label for r in read_manifest(folder)] == [TOP.split()]
    assert {Path(p).suffix for p in paths} == {".zip", ".csv"}
    with pytest.raises(Exception, match="export name"):
        client.predict("carol", "../../outside", "", "", "", "", api_name="/export")
    assert not (server[2].parent / "outside").exists()


def test_twenty_annotators_saving_at_once_all_land(server) -> None:
    # gradio_client's 20 s request timeout is the client's, not what is tested: on a loaded
    # 2-core machine twenty uploads at once can take longer; the saves must all land
    clients = [Client(server[0], verbose=False, httpx_kwargs={"timeout": 120})
               for _ in range(20)]
    ids, errors = [None] * 20, []
    barrier = threading.Barrier(20)

    def work(i):
        try:
            barrier.wait()
            ids[i] = save(clients[i], f"crowd{i:02d}", paths=EXAMPLE_VIEWS[i % 6:i % 6 + 1])[1]
        except Exception as exc:  # noqa: BLE001 - collected and asserted below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(20)]
    [t.start() for t in threads]
    [t.join(150) for t in threads]
    assert not errors and len(set(ids)) == 20
    con = sqlite3.connect(server[2] / "grasp_app.sqlite3")
    names = {r[0] for r in con.execute("SELECT annotator FROM corrections WHERE id IN "
                                       f"({','.join('?' * 20)})", ids)}
    assert names == {f"crowd{i:02d}" for i in range(20)}
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"


def test_retrain_promote_rollback_through_the_client(client) -> None:
    save(client, "dave", "reach:side close:power")
    save(client, "dave", "reach:top close:pinch", paths=EXAMPLE_VIEWS[:2])
    job = client.submit("admin", 1, 6, False, 1e-3, api_name="/retrain")
    line = job.result()[0]
    assert "Job" in line
    end = time.time() + 120
    while time.time() < end:
        line, comparison, versions, details, _ = client.predict(api_name="/retrain_status")
        if details["state"] not in ("queued", "running"):
            break
        time.sleep(0.3)
    assert details["state"] == "succeeded", line
    assert [r[0] for r in comparison["data"]] == ["regression", "corrections", LIKELIER_ROW]
    new = details["result"]["version"]
    assert predict(client)[0]["model_version"] == 1  # nothing changes until promoted
    msg, _ = client.predict("admin", new, api_name="/promote")
    assert f"version {new}" in msg and predict(client)[0]["model_version"] == new
    msg, _ = client.predict("admin", 1, api_name="/rollback")
    assert "version 1" in msg and predict(client)[0]["model_version"] == 1


@pytest.fixture(scope="module")
def auth_url(tmp_path_factory):
    root = tmp_path_factory.mktemp("auth")
    users = {"ann": User("ann", "ann-pw"), "boss": User("boss", "boss-pw", "admin")}
    url, _ = launch("auth", root / "data", make_checkpoint(root / "w.pt"), users=users)
    return url


def test_auth_decides_who_saves_and_only_admins_administer(auth_url) -> None:
    # gradio answers a wrong password with 400, which the client raises as this ValueError
    with pytest.raises(ValueError, match="Could not login"):
        Client(auth_url, auth=("ann", "wrong"), verbose=False)
    ann = Client(auth_url, auth=("ann", "ann-pw"), verbose=False)
    msg, cid = save(ann, "someone-else")
    assert msg.startswith("ann saved")
    for call in (lambda: ann.predict("", 1, api_name="/promote"),
                 lambda: ann.predict("", 1, api_name="/rollback"),
                 lambda: ann.predict("", 1, 6, False, 1e-3, api_name="/retrain")):
        with pytest.raises(Exception, match="ann is not an admin"):
            call()
    boss = Client(auth_url, auth=("boss", "boss-pw"), verbose=False)
    assert "marked accepted by boss" in boss.predict("", cid, api_name="/review_accept")
    assert "Deleted record" in boss.predict("", cid, api_name="/delete_correction")


def test_a_save_is_bound_to_the_views_predicted_on(client, server) -> None:
    """/predict's trailing output is the prediction id; /save_correction's trailing argument."""
    out = predict(client, EXAMPLE_VIEWS[:3])
    assert len(out) == 10 and out[9] == out[0]["prediction_id"]
    pid = out[9]
    con = sqlite3.connect(server[2] / "grasp_app.sqlite3")
    count = "SELECT COUNT(*) FROM corrections"
    before = con.execute(count).fetchone()[0]
    with pytest.raises(Exception, match="not the ones the answer was predicted on"):
        client.predict(files(EXAMPLE_VIEWS[3:]), out[5], TOP, "erin", "", 1, pid,
                       api_name="/save_correction")
    assert con.execute(count).fetchone()[0] == before
    msg, cid = client.predict(files(EXAMPLE_VIEWS[:3]), "fail", TOP, "erin", "", 7, pid,
                              api_name="/save_correction")
    assert msg == f"erin saved a correction as record {cid}." or msg.startswith("erin accepted")
    row = con.execute("SELECT predicted, model_version, predicted_prob FROM corrections "
                      "WHERE id = ?", (cid,)).fetchone()
    assert row == (out[5], 1, pytest.approx(out[0]["prob"]))  # the server's record, not the call
    with pytest.raises(Exception, match="already saved"):
        client.predict(files(EXAMPLE_VIEWS[:3]), "", TOP, "erin", "", 1, pid,
                       api_name="/save_correction")


def test_an_old_style_save_without_a_prediction_id_still_works(client, server) -> None:
    msg, cid = save(client, "frank")  # six arguments, as before prediction ids
    assert msg == f"frank saved a correction as record {cid}."
    con = sqlite3.connect(server[2] / "grasp_app.sqlite3")
    row = con.execute("SELECT predicted, predicted_prob, prediction_id FROM corrections "
                      "WHERE id = ?", (cid,)).fetchone()
    assert row == ("reach:top fail", None, None)
