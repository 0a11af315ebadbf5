"""Reports in a real headless browser: every figure of ``report.html`` loads and the page fits
a 1,280 px wide window (no horizontal scrolling).

Chromium and its driver come from Debian (``chromium chromium-driver``, in the Makefile's
``DEBIAN_PKGS``); the driver is given by path, so Selenium never looks for one on the network.
Without them the tests skip and say why.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from conftest import marina_logs_folder
from linesam.cli import main

CHROMIUM = Path(os.environ.get("LINESAM_TEST_CHROMIUM", "/usr/bin/chromium"))
CHROMEDRIVER = Path(os.environ.get("LINESAM_TEST_CHROMEDRIVER", "/usr/bin/chromedriver"))
VIEWPORT = (1280, 900)  # the width a report must fit, and a laptop's height [CSS px]


@pytest.fixture(scope="module")
def browser():
    webdriver = pytest.importorskip("selenium.webdriver",
                                    reason="selenium is not installed (pip install -e '.[dev]')")
    for p, pkg in ((CHROMIUM, "chromium"), (CHROMEDRIVER, "chromium-driver")):
        if not p.is_file():
            pytest.skip(f"{p} not found: install the Debian package {pkg} (make system-deps)")
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = str(CHROMIUM)
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--hide-scrollbars", f"--window-size={VIEWPORT[0]},{VIEWPORT[1]}"):
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(executable_path=str(CHROMEDRIVER)), options=opts)
    driver.set_page_load_timeout(60)
    yield driver
    driver.quit()


def open_report(driver, folder: Path) -> dict:
    """Load ``folder/report.html`` and measure it: the images (natural width, complete), the
    page's scroll width and the window's inner width [CSS px]."""
    driver.get((folder / "report.html").resolve().as_uri())
    return driver.execute_script(
        "return {imgs: Array.from(document.images).map(i => ({alt: i.alt, complete: i.complete,"
        " w: i.naturalWidth, shown: i.getBoundingClientRect().width})),"
        " scroll: document.documentElement.scrollWidth, body: document.body.scrollWidth,"
        " inner: window.innerWidth};")


def assert_readable(page: dict, n_figures: int) -> None:
    assert page["inner"] == VIEWPORT[0], page["inner"]
    assert len(page["imgs"]) == n_figures > 0
    for img in page["imgs"]:
        assert img["complete"] and img["w"] > 0, img["alt"][:80]
        assert 0 < img["shown"] <= page["inner"], img
    assert page["scroll"] <= page["inner"] and page["body"] <= page["inner"], page


def test_arena_reports_load_and_fit_the_window(browser, tmp_path):
    one, many = tmp_path / "one", tmp_path / "many"
    assert main(["run", "--preset", "slam", "--conditions", "slam", "--backends",
                 "kf,phd,dr,ekf,isam2", "--steps", "10", "--out", str(one), "--quiet"]) == 0
    assert main(["run", "--seeds", "0-1", "--steps", "8", "--jobs", "1", "--out", str(many),
                 "--quiet"]) == 0
    for out in (one, many):
        page = open_report(browser, out)
        assert_readable(page, (out / "report.md").read_text().count("!["))
    alts = [i["alt"] for i in open_report(browser, one)["imgs"]]
    assert any(a.startswith("Each back-end's final map") for a in alts)


def test_graph_report_loads_and_fits_the_window(browser, tmp_path):
    run = tmp_path / "run"
    assert main(["run", "--preset", "slam", "--conditions", "slam", "--backends", "batch",
                 "--steps", "8", "--out", str(run), "--quiet"]) == 0
    graph = next(run.glob("graph_*.txt"))
    out = tmp_path / "solved"
    assert main(["solve-graph", str(graph), "--out", str(out)]) == 0
    assert_readable(open_report(browser, out), 1)


DATA = marina_logs_folder()


@pytest.mark.skipif(not (DATA / "_040825_1735_DGPS.log").exists(),
                    reason=f"the marina navigation logs are not at {DATA}")
def test_marina_report_shows_the_maps_and_fits_the_window(browser, tmp_path):
    out = tmp_path / "m"
    assert main(["marina", "--simulate-sonar", "--nav", str(DATA), "--backends",
                 "dr,ekf,kf", "--max-steps", "25", "--out", str(out), "--quiet"]) == 0
    page = open_report(browser, out)
    assert_readable(page, (out / "report.md").read_text().count("!["))
    assert any(i["alt"].startswith("Each back-end's final map") for i in page["imgs"])
