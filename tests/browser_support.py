"""Shared helpers of the browser tests: Debian's Chromium driven by Playwright, one per module.

A module uses them as::

    pytestmark = needs_chromium
    _one_chromium = one_chromium  # stops the module's Chromium after its last test
"""

from __future__ import annotations

import os
import shutil
from contextlib import contextmanager

import pytest

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]

needs_chromium = pytest.mark.skipif(not os.path.exists(CHROMIUM),
                                    reason="Debian's chromium is not installed (.ci/run "
                                           "installs it)")

_CHROMIUM: list = []  # (playwright, browser), started by the first page a module asks for


@pytest.fixture(scope="module", autouse=True)
def one_chromium():
    """One Chromium for a module's tests (each gets its own context: no cookies, storage or
    cache shared), stopped after the last."""
    yield
    if _CHROMIUM:
        playwright, browser = _CHROMIUM.pop()
        browser.close()
        playwright.stop()


@contextmanager
def browser_page(width: int, height: int):
    """A fresh page of that size, in a fresh context of the module's Chromium, closed
    afterwards."""
    if not _CHROMIUM:
        from playwright.sync_api import sync_playwright
        playwright = sync_playwright().start()
        _CHROMIUM.append((playwright, playwright.chromium.launch(executable_path=CHROMIUM,
                                                                 args=ARGS)))
    context = _CHROMIUM[0][1].new_context(viewport={"width": width, "height": height})
    try:
        yield context.new_page()
    finally:
        context.close()
