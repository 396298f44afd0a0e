"""A real headless browser for the web map's tests and benchmark: Debian's chromium driven by selenium through
/usr/bin/chromedriver. Without them the tests skip (with the reason), unless ``SWARMCTL_REQUIRE_CHROMIUM=1``
(``.ci/run`` sets it), where a missing browser fails them."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Any


def missing() -> str | None:
    """Why no browser can be driven here, or None."""
    if not (shutil.which("chromium") or Path("/usr/bin/chromium").exists()):
        return "Debian's chromium is not installed (apt-get install chromium chromium-driver; CI does)"
    if not (shutil.which("chromedriver") or Path("/usr/bin/chromedriver").exists()):
        return "chromedriver is not installed (apt-get install chromium-driver; CI does)"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (pip install -e '.[dev]')"
    return None


def require() -> None:
    """Skip the calling test (or fail it, under SWARMCTL_REQUIRE_CHROMIUM=1) when no browser can be driven."""
    import pytest

    why = missing()
    if why is None:
        return
    if os.environ.get("SWARMCTL_REQUIRE_CHROMIUM") == "1":
        pytest.fail(f"{why}, and SWARMCTL_REQUIRE_CHROMIUM=1 requires it")
    pytest.skip(why)


def chrome(width: int = 1400, height: int = 900) -> Any:
    """A headless chromium (its own throw-away profile); the caller quits it."""
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    opts = Options()
    opts.binary_location = shutil.which("chromium") or "/usr/bin/chromium"
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                f"--window-size={width},{height}", "--no-first-run", "--disable-extensions",
                f"--user-data-dir={tempfile.mkdtemp(prefix='swarmctl-chromium-')}"):
        opts.add_argument(arg)
    service = Service(shutil.which("chromedriver") or "/usr/bin/chromedriver")
    return webdriver.Chrome(service=service, options=opts)
