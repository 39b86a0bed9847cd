"""Users with hashed passwords, the add-user command, and login throttling (live server too)."""

from __future__ import annotations

import io
import logging
import sys

import httpx
import pytest
from app_support import launch, make_checkpoint

from grasp_demo import cli
from grasp_demo.app.auth import (
    AuthFileError,
    LoginThrottle,
    LoginThrottled,
    User,
    hash_password,
    login_client,
    read_auth_file,
    verify_password,
)
from grasp_demo.app.context import AppContext


def test_hashed_passwords_verify_and_plain_ones_still_work() -> None:
    h = hash_password("s3cret")
    assert h.startswith("scrypt$") and "s3cret" not in h
    assert verify_password(h, "s3cret") and not verify_password(h, "s3cret ")
    assert hash_password("s3cret") != h  # a fresh salt each time
    assert verify_password("plain", "plain") and not verify_password("plain", "Plain")
    assert not verify_password("scrypt$broken", "x")


def test_add_user_writes_a_hash_the_app_reads(tmp_path, monkeypatch) -> None:
    f = tmp_path / "users.txt"
    f.write_text("# the team\nboss:boss-pw:admin\n")
    monkeypatch.setattr(sys, "stdin", io.StringIO("ann-pw\n"))
    assert cli.main(["add-user", "--auth", str(f), "ann", "--password-stdin"]) == 0
    text = f.read_text()
    assert "ann-pw" not in text and text.startswith("# the team\nboss:boss-pw:admin\n")
    users = read_auth_file(f)
    assert users["ann"].role == "annotator" and verify_password(users["ann"].password, "ann-pw")
    monkeypatch.setattr(sys, "stdin", io.StringIO("new\n"))  # again: replaced, not doubled
    assert cli.main(["add-user", "--auth", str(f), "ann", "--role", "admin",
                     "--password-stdin"]) == 0
    users = read_auth_file(f)
    assert users["ann"].admin and verify_password(users["ann"].password, "new")
    assert f.read_text().count("ann:") == 1


def test_add_user_refuses_bad_names_and_empty_passwords(tmp_path, monkeypatch, capsys) -> None:
    f = tmp_path / "users.txt"
    for name, pw in (("a:b", "x"), ("bad\u202ename", "x"), ("ok", "")):
        monkeypatch.setattr(sys, "stdin", io.StringIO(pw + "\n"))
        assert cli.main(["add-user", "--auth", str(f), name, "--password-stdin"]) == 2
        assert "error:" in capsys.readouterr().err
    assert not f.exists()
    f.write_text("boss:x:admin\nbad\u202ename:pw\n")
    with pytest.raises(AuthFileError, match="printable"):
        read_auth_file(f)


def test_throttle_locks_a_user_and_a_client_then_lets_go() -> None:
    now = [0.0]
    t = LoginThrottle(max_failures=3, window_s=60, lock_s=100, clock=lambda: now[0])
    for _ in range(2):
        t.failed("ann", "10.0.0.1")
    t.check("ann", "10.0.0.1")  # 2 of 3: still allowed
    t.failed("ann", "10.0.0.1")
    with pytest.raises(LoginThrottled, match="user 'ann'; try again in 100 s"):
        t.check("ann", None)
    with pytest.raises(LoginThrottled, match="client 10.0.0.1"):
        t.check("boss", "10.0.0.1")  # the same client trying another name
    t.check("boss", "10.0.0.2")
    now[0] = 101.0
    t.check("ann", "10.0.0.1")  # the lock has run out
    now[0] = 200.0
    t.failed("ann", None)
    now[0] = 300.0  # failures older than the window are forgotten
    t.failed("ann", None)
    t.failed("ann", None)
    t.check("ann", None)


def test_guesses_from_elsewhere_do_not_lock_a_user_out_of_the_machines_they_use() -> None:
    now = [0.0]
    t = LoginThrottle(max_failures=3, window_s=60, lock_s=100, trust_s=1000,
                      clock=lambda: now[0])
    t.succeeded("ann", "10.0.0.5")  # ann logs in from her machine
    for _ in range(3):
        t.failed("ann", "10.0.0.1")  # someone guesses her password from elsewhere
    with pytest.raises(LoginThrottled, match="try again in 100 s") as err:
        t.check("ann", "10.0.0.1")
    assert err.value.retry_after_s == 100
    with pytest.raises(LoginThrottled, match="client 10.0.0.1"):
        t.check("boss", "10.0.0.1")
    with pytest.raises(LoginThrottled, match="user 'ann'"):
        t.check("ann", "10.0.0.6")  # a machine she never logged in from
    t.check("ann", "10.0.0.5")  # hers still lets her in
    now[0] = 1500.0
    for _ in range(3):
        t.failed("ann", "10.0.0.2")
    with pytest.raises(LoginThrottled, match="user 'ann'; try again in 100 s"):
        t.check("ann", "10.0.0.5")  # her last login there is older than trust_s


def test_check_login_refuses_with_a_message_after_ten_failures(tmp_path, caplog) -> None:
    from fastapi import HTTPException
    ctx = AppContext.create(tmp_path / "d", make_checkpoint(tmp_path / "w.pt"),
                            users={"ann": User("ann", hash_password("pw"), "admin")})
    assert ctx.check_login("ann", "pw")
    with caplog.at_level(logging.WARNING, logger="grasp_demo.auth"):
        token = login_client.set("127.0.0.9")
        try:
            assert not any(ctx.check_login("ann", f"guess{i}") for i in range(10))
            with pytest.raises(HTTPException) as err:
                ctx.check_login("ann", "pw")  # even the right password, while locked
        finally:
            login_client.reset(token)
    assert err.value.status_code == 429 and "too many failed logins" in err.value.detail
    assert err.value.headers == {"Retry-After": "300"}
    assert "login locked" in caplog.text


def test_a_live_server_throttles_password_guessing(tmp_path) -> None:
    users = {"ann": User("ann", hash_password("ann-pw")), "boss": User("boss", "b", "admin")}
    url, _ = launch("throttle", tmp_path / "data", make_checkpoint(tmp_path / "w.pt"),
                    users=users)
    codes = []
    with httpx.Client(base_url=url, timeout=30) as c:
        for i in range(12):
            r = c.post("/login", data={"username": "ann", "password": f"wrong{i}"})
            codes.append(r.status_code)
        last = c.post("/login", data={"username": "ann", "password": "ann-pw"})
    assert codes[:10] == [400] * 10 and codes[10:] == [429, 429]
    assert last.status_code == 429 and "too many failed logins" in last.json()["detail"]
