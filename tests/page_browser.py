"""The operator page's tests' browser: a real headless Chromium under Selenium (skipped where it is not installed,
failed in CI), and how they find, wait for and click what the page draws."""

from __future__ import annotations

import os
import shutil
import time

import pytest
from server_harness import TOKEN, wait_until

INSTALL = "apt-get install -y chromium chromium-driver (Debian), and the dev extra's selenium"


def browser_or_skip():
    """A headless Chromium under Selenium; skipped (failed in CI) where it is not installed."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    driver_path = shutil.which("chromedriver")
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        webdriver = None
    if webdriver is None or not chromium or not driver_path:
        missing = ", ".join(n for n, ok in [("selenium", webdriver), ("chromium", chromium),
                                             ("chromedriver", driver_path)] if not ok)  # fmt: skip
        message = f"the status page tests need a real browser: {missing} not found; install: {INSTALL}"
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)
    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"):
        options.add_argument(arg)
    options.add_argument("--window-size=1400,1100")
    driver = webdriver.Chrome(service=Service(driver_path), options=options)
    driver.set_script_timeout(10)
    return driver


def fresh_page(browser, url: str):
    """The page at `url`, freshly opened in a tab without a token."""
    browser.get(url + "/")
    browser.execute_script("sessionStorage.clear()")
    browser.get(url + "/")
    return browser


def q(driver, css: str):
    return driver.find_elements("css selector", css)


def card_text(driver, robot_id: str, css: str) -> str:
    found = q(driver, f'article[data-robot="{robot_id}"] {css}')
    return found[0].text if found else ""


def until(condition, timeout: float = 15.0, what: str = "") -> None:
    """Wait for `condition`; an element not drawn yet (or redrawn meanwhile) counts as not yet."""
    from selenium.common.exceptions import StaleElementReferenceException

    def holds() -> bool:
        try:
            return bool(condition())
        except (IndexError, StaleElementReferenceException):
            return False

    assert wait_until(holds, timeout=timeout, interval=0.1), f"timed out waiting for {what or condition}"


def enter_token(driver, token: str = TOKEN) -> None:
    q(driver, "#token")[0].send_keys(token)
    q(driver, "#token-use")[0].click()
    until(lambda: q(driver, "#token-state")[0].get_attribute("data-set") == "yes", what="the token to be set")


def click(driver, robot_id: str, css: str) -> None:
    """Click a button of the robot's card (found again if the page redrew it meanwhile, as a person would)."""
    from selenium.common.exceptions import StaleElementReferenceException

    for _ in range(5):
        try:
            q(driver, f'article[data-robot="{robot_id}"] {css}')[0].click()
            return
        except StaleElementReferenceException:
            time.sleep(0.05)
    raise AssertionError(f"{css} of {robot_id} kept being redrawn")
