"""Headless Chromium for tests (Debian's ``chromium`` driven by Playwright), kept to
loopback: no background networking, no updates, every host name unresolvable."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pytest

CHROMIUM_ARGS = ["--disable-background-networking", "--disable-component-update",
                 "--no-first-run", "--host-resolver-rules=MAP * ~NOTFOUND",
                 "--no-sandbox"]


def chromium_path() -> str:
    """Debian's chromium, or skip saying why."""
    for name in ("chromium", "chromium-browser"):
        p = shutil.which(name)
        if p:
            return p
    pytest.skip("chromium is not installed (apt install chromium; .ci/run does)")


@contextmanager
def browser_page() -> Iterator[Any]:
    """A Playwright page in headless Chromium; skips when either is missing."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("Playwright for Python is not installed (the test extra has it)")
    exe = chromium_path()
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=exe, headless=True, args=CHROMIUM_ARGS)
        try:
            yield b.new_page()
        finally:
            b.close()
