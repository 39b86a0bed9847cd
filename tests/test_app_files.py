"""Who may read stored data: Gradio's file route never serves the data folder; stored views and
exports are handed out as checked copies; exports are kept per user, checked against symlinks and
never overwritten; a deleted record's views leave the disk."""

from __future__ import annotations

import os
from pathlib import Path

import gradio as gr
import httpx
import pytest
from app_support import EXAMPLE_VIEWS, Req, launch, make_checkpoint
from gradio_client import Client, handle_file

from grasp_demo.app import handlers as H
from grasp_demo.app import records as R
from grasp_demo.app.auth import hash_password
from grasp_demo.app.context import AppContext, User

TOP = "reach:top close:power"
PASSWORDS = {"ann": "ann-pw", "bob": "bob-pw", "boss": "boss-pw"}


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("w") / "grasp_net.pt")


@pytest.fixture()
def ctx(tmp_path, weights) -> AppContext:
    users = {n: User(n, hash_password(p), "admin" if n == "boss" else "annotator")
             for n, p in PASSWORDS.items()}
    return AppContext.create(tmp_path / "data", weights, users=users)


def _save(ctx, who: str, views=EXAMPLE_VIEWS, corrected=TOP) -> int:
    return H.save_correction(ctx, Req(who), views, "reach:top fail", corrected, "", "", 1)["id"]


# --------------------------------------------------------------------------- the file route


@pytest.fixture(scope="module")
def served(tmp_path_factory, weights):
    data = tmp_path_factory.mktemp("served") / "data"
    users = {n: User(n, hash_password(p), "admin" if n == "boss" else "annotator")
             for n, p in PASSWORDS.items()}
    url, demo = launch("files", data, weights, users=users)
    return url, demo.grasp_ctx


def _login(url: str, user: str) -> httpx.Client:
    c = httpx.Client(base_url=url, timeout=30)
    r = c.post("/login", data={"username": user, "password": PASSWORDS[user]})
    assert r.status_code == 200, r.text
    return c


def test_the_file_route_serves_no_stored_file_to_any_user(served) -> None:
    url, ctx = served
    bob = Client(url, auth=("bob", PASSWORDS["bob"]), verbose=False)
    _, cid = bob.predict([handle_file(p) for p in EXAMPLE_VIEWS], "reach:top fail", TOP, "", "",
                         1, api_name="/save_correction")
    bob.predict("", "bob-rep", "", "", "", "", api_name="/export")
    models = ctx.store.data_dir / "models"
    models.mkdir(exist_ok=True)
    (models / "v002_1.pt").write_bytes(b"weights")
    data = ctx.store.data_dir
    secret = [data / "grasp_app.sqlite3", data / "grasp_app.sqlite3-wal",
              data / "grasp_app.sqlite3-shm", models / "v002_1.pt", ctx.registry.shipped,
              data / "exports" / "bob" / "bob-rep.zip", data / "exports" / "bob" / "bob-rep.csv",
              data / "exports" / "bob" / "bob-rep" / "manifest.jsonl",
              ctx.store.view_path(ctx.store.query(
                  "SELECT sha256 FROM correction_views WHERE correction_id = ?", (cid,))[0][0])]
    assert [p for p in secret if not p.is_file()] == []
    for user in ("ann", "bob", "boss"):  # not even the owner, not even an admin
        c = _login(url, user)
        try:
            for p in secret:
                r = c.get(f"/gradio_api/file={p}")
                assert r.status_code in (403, 404), (user, p, r.status_code)
            assert c.get(f"/gradio_api/file={EXAMPLE_VIEWS[0]}").status_code == 200
        finally:
            c.close()


def test_exports_are_downloaded_by_their_owner_or_an_admin(ctx) -> None:
    _save(ctx, "bob")
    H.export(ctx, Req("bob"), "", "rep", H.filters())
    H.export(ctx, Req("ann"), "", "mine", H.filters())
    bob_choices = R.export_choices(ctx, Req("bob"), "")
    assert [label.split(" ")[0] for label, _ in bob_choices] == ["rep"]
    assert len(R.export_choices(ctx, Req("boss"), "")) == 2
    eid = bob_choices[0][1]
    for who in ("bob", "boss"):
        got = R.download_export(ctx, Req(who), "", eid)
        assert sorted(Path(p).suffix for p in got) == [".csv", ".zip"]
        assert not any(str(ctx.store.data_dir) in p for p in got)  # copies, outside
    with pytest.raises(gr.Error, match="belongs to 'bob'"):
        R.download_export(ctx, Req("ann"), "", eid)


def test_record_views_are_copies_and_a_deleted_record_loses_its_files(ctx) -> None:
    a = _save(ctx, "ann", views=EXAMPLE_VIEWS[:3])
    b = _save(ctx, "bob", views=EXAMPLE_VIEWS[2:4])  # shares one view with a
    got = R.record_views(ctx, Req("bob"), "", a)
    assert [Path(p).read_bytes() for p in got] == [Path(p).read_bytes()
                                                   for p in EXAMPLE_VIEWS[:3]]
    files = lambda: sorted(p.name for p in ctx.store.views_dir.rglob("*") if p.is_file())  # noqa
    assert len(files()) == 4
    H.delete(ctx, Req("ann"), "", a)
    assert len(files()) == 2  # the view b still uses stays
    with pytest.raises(gr.Error, match=f"no correction {a}"):
        R.record_views(ctx, Req("bob"), "", a)
    assert R.record_views(ctx, None, "", a, check=False) == []  # a stale table row: no views
    H.undo(ctx, Req("bob"), "")
    assert files() == [] and ctx.store.query("SELECT COUNT(*) FROM view_files")[0][0] == 0
    assert b


def test_a_work_queue_keeps_the_views_its_items_use(ctx, tiny_dataset) -> None:
    from grasp_demo.app import admin as A
    sid = A.import_session(ctx, Req("boss"), "", str(tiny_dataset))["id"]
    item = A.next_item(ctx, Req("ann"), "", sid)
    assert not any(str(ctx.store.data_dir) in p for p in item["files"])
    before = sum(1 for p in ctx.store.views_dir.rglob("*") if p.is_file())
    cid = H.save_correction(ctx, Req("ann"), item["files"], TOP, TOP, "", "", 1,
                            item["item"])["id"]
    H.delete(ctx, Req("ann"), "", cid)
    assert sum(1 for p in ctx.store.views_dir.rglob("*") if p.is_file()) == before


def test_unreferenced_view_files_are_swept_at_start(ctx, weights) -> None:
    _save(ctx, "ann", views=EXAMPLE_VIEWS[:1])
    stray = ctx.store.views_dir / "ab" / ("ab" + "0" * 62 + ".png")
    stray.parent.mkdir(parents=True, exist_ok=True)
    stray.write_bytes(b"left by a save cut short")
    AppContext.create(ctx.store.data_dir, weights)
    assert not stray.exists()
    assert sum(1 for p in ctx.store.views_dir.rglob("*") if p.is_file()) == 1


# --------------------------------------------------------------------------- exports


def test_exports_of_names_sharing_a_stem_do_not_clobber(ctx) -> None:
    _save(ctx, "ann")
    one = H.export(ctx, Req("ann"), "", "rep", H.filters())
    two = H.export(ctx, Req("ann"), "", "rep.v2", H.filters())
    own = ctx.store.data_dir / "exports" / "ann"
    assert sorted(p.name for p in own.iterdir()) == ["rep", "rep.csv", "rep.v2", "rep.v2.csv",
                                                     "rep.v2.zip", "rep.zip"]
    assert one["folder"] != two["folder"]


def test_an_export_never_replaces_another(ctx) -> None:
    _save(ctx, "ann")
    H.export(ctx, Req("ann"), "", "rep", H.filters())
    csv = ctx.store.data_dir / "exports" / "ann" / "rep.csv"
    first = csv.read_bytes()
    _save(ctx, "bob", corrected="reach:side close:power")
    with pytest.raises(gr.Error, match="'rep' is taken"):
        H.export(ctx, Req("ann"), "", "rep", H.filters())
    assert csv.read_bytes() == first
    H.export(ctx, Req("bob"), "", "rep", H.filters())  # another user: their own folder
    assert (ctx.store.data_dir / "exports" / "bob" / "rep.csv").read_bytes() != first
    assert not list((ctx.store.data_dir / "exports").rglob("*.partial"))


def test_an_export_name_that_collides_with_a_file_is_refused(ctx) -> None:
    _save(ctx, "ann")
    own = ctx.store.data_dir / "exports" / "ann"
    own.mkdir(parents=True)
    (own / "notes").write_text("mine")
    with pytest.raises(gr.Error, match="notes already exists .*a file"):
        H.export(ctx, Req("ann"), "", "notes", H.filters())
    assert (own / "notes").read_text() == "mine"


@pytest.mark.parametrize("planted", ["rep.csv", "rep.zip", "rep"])
def test_symlinks_planted_in_exports_are_not_written_through(ctx, tmp_path, planted) -> None:
    _save(ctx, "ann")
    own = ctx.store.data_dir / "exports" / "ann"
    own.mkdir(parents=True)
    outside = tmp_path / "outside"
    outside.mkdir()
    target = outside / "victim"
    os.symlink(target, own / planted)
    with pytest.raises(gr.Error, match="symlink"):
        H.export(ctx, Req("ann"), "", "rep", H.filters())
    assert not target.exists() and list(outside.iterdir()) == []


def test_a_symlinked_user_folder_is_refused(ctx, tmp_path) -> None:
    _save(ctx, "ann")
    exports = ctx.store.data_dir / "exports"
    exports.mkdir()
    (tmp_path / "elsewhere").mkdir()
    os.symlink(tmp_path / "elsewhere", exports / "ann")
    with pytest.raises(gr.Error, match="symlink"):
        H.export(ctx, Req("ann"), "", "rep", H.filters())
    assert list((tmp_path / "elsewhere").iterdir()) == []


def test_owner_names_that_are_not_file_names_get_a_folder_of_their_own() -> None:
    from grasp_demo.app.files import owner_folder
    assert owner_folder("ann") == "ann"
    odd = [owner_folder(n) for n in ("../boss", "a/b", "~x", ".hidden", "zoë")]
    assert all(n.startswith("~") and "/" not in n for n in odd) and len(set(odd)) == 5
