"""Headless Debian Chromium driven by Selenium through the system chromedriver (Selenium
Manager is never asked to download anything): the console's browser tests and benchmark."""

from __future__ import annotations

from pathlib import Path
from typing import Any

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
FLAGS = ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage", "--window-size=1400,1100")
MISSING = "Chromium and chromedriver are missing: run `bash scripts/setup.sh --browser` (make test does)"


def available() -> bool:
    """True if the system browser and its driver are installed."""
    return CHROMIUM.exists() and CHROMEDRIVER.exists()


def start_chromium(profile_dir: Path) -> Any:
    """A Selenium driver of a fresh headless Chromium (its profile in ``profile_dir``)."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = str(CHROMIUM)
    for flag in FLAGS:
        opts.add_argument(flag)
    opts.add_argument(f"--user-data-dir={profile_dir}")
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=opts)
    driver.set_page_load_timeout(60)
    return driver
