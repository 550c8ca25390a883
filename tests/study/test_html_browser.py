"""The report page in a real browser: headless Chromium driven by Selenium.

Needs Debian's ``chromium`` and ``chromium-driver`` packages and the ``selenium`` wheel
(``apt-get install chromium chromium-driver``; ``pip install -e '.[test]'``). Without
them these tests skip on a developer's machine and fail when ``CI`` is set: CI installs
them, so their absence there means the page would silently stop being tested.
Set ``ALWORK_CHROMIUM`` / ``ALWORK_CHROMEDRIVER`` to use other binaries.
"""

from __future__ import annotations

import io
import json
import math
import os
import shutil

import numpy as np
import pandas as pd
import pytest

from alwork.study.report import write_report
from html_study import build_study

HOW = ("install Chromium and its driver (Debian: apt-get install chromium chromium-driver) and "
       "selenium (pip install -e '.[test]')")


def _binary(env: str, name: str) -> str | None:
    return os.environ.get(env) or shutil.which(name)


@pytest.fixture(scope="module")
def browser():
    chromium, driver = _binary("ALWORK_CHROMIUM", "chromium"), _binary("ALWORK_CHROMEDRIVER", "chromedriver")
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        chromium = None
    if not chromium or not driver:
        message = f"no headless browser for the page tests: {HOW}"
        if os.environ.get("CI"):
            pytest.fail(f"{message}; CI is set, and CI must run the browser tests", pytrace=False)
        pytest.skip(message)
    opts = webdriver.ChromeOptions()
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1300,2400", "--force-device-scale-factor=1"):
        opts.add_argument(arg)
    opts.binary_location = chromium
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    b = webdriver.Chrome(service=Service(driver), options=opts)
    yield b
    b.quit()


@pytest.fixture(scope="module")
def page(browser, tmp_path_factory):
    """The page of a 3-seed study, loaded once: (browser, report folder)."""
    tmp = tmp_path_factory.mktemp("browser")
    engine = build_study(tmp, seeds={"random": (0, 1, 2), "count": (0, 1, 2), "mi": (0, 1, 2)}, rounds=3)
    out = tmp / "out"
    write_report(engine, "pg", out, primary=("mi",), html=True, detect_top=0)
    engine.dispose()
    browser.get((out / "report.html").as_uri())
    return browser, out


def _drawn_pixels(browser, element_id: str) -> int:
    """Pixels of the element's screenshot that are not (near) white."""
    from PIL import Image

    png = browser.find_element("id", element_id).screenshot_as_png
    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int64)
    return int((rgb.sum(axis=2) < 3 * 235).sum())


def test_the_page_loads_without_a_console_error(page):
    browser, _ = page
    errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    assert errors == []
    assert browser.title == "Study pg"
    load_ms = browser.execute_script("const t = performance.timing; return t.loadEventEnd - t.navigationStart;")
    assert 0 <= load_ms < 2000


def test_the_curve_and_the_viewer_draw(page):
    browser, _ = page
    # The curve: three strategies' lines, bands and dots; the viewer: the ring of points,
    # the range rings, the car and the ego vehicle. A blank canvas has only its border.
    assert _drawn_pixels(browser, "curve-canvas") > 3000
    assert _drawn_pixels(browser, "bev-canvas") > 3000


def test_hovering_a_dot_names_its_strategy_seed_round_labels_and_value(page):
    browser, _ = page
    text = browser.execute_script("""
        const c = document.getElementById('curve-canvas'), r = c.getBoundingClientRect();
        const h = c.hits.find((h) => h.row.strategy === 'mi' && h.row.seed === 1 && h.row.round === 2);
        c.dispatchEvent(new MouseEvent('mousemove', {clientX: r.left + h.x * r.width / c.width,
                                                     clientY: r.top + h.y * r.height / c.height}));
        const tip = document.getElementById('curve-tip');
        return tip.style.display === 'block' ? tip.textContent : null;""")
    # mi's round 2 of seed 1: 6 frames acquired; per test frame tp = min(2, 12 // 4) = 2,
    # fp = 2 (seed 1), fn = 0: F1 = 4 / 6.
    assert text == "mi, seed 1, round 2\n6 frames, 6 boxes acquired\ntest_urban f1@0.5 = 0.667"


def test_clicking_the_second_pick_shows_that_frame_and_its_score(page):
    browser, _ = page
    from selenium.webdriver.support.ui import Select

    Select(browser.find_element("id", "viewer-seed")).select_by_value("0")
    Select(browser.find_element("id", "viewer-round")).select_by_value("1")
    Select(browser.find_element("id", "viewer-rule")).select_by_value("mi")
    info = browser.find_element("id", "frame-info")
    first_ref, first_score = info.get_attribute("data-ref"), browser.find_element("id", "frame-score").text
    before = browser.find_element("id", "bev-canvas").screenshot_as_png
    buttons = browser.find_elements("css selector", "#pick-list button")
    assert len(buttons) == 3
    buttons[1].click()
    second_ref = browser.find_element("id", "frame-info").get_attribute("data-ref")
    assert second_ref == buttons[1].get_attribute("data-ref") != first_ref
    # mi scores frame i as i: its picks in round 1 are frames 11 then 10.
    assert first_ref.endswith("pool_urban/000011") and second_ref.endswith("pool_urban/000010")
    assert first_score == "score: 11.00"
    assert browser.find_element("id", "frame-score").text == "score: 10.00"
    assert browser.find_element("id", "bev-canvas").screenshot_as_png != before
    assert "active" in buttons[1].get_attribute("class")


def _page_table(browser, name: str) -> pd.DataFrame:
    table = browser.find_element("id", f"table-{name}")
    columns = json.loads(table.get_attribute("data-columns"))
    rows = [json.loads(tr.get_attribute("data-row"))
            for tr in table.find_elements("css selector", "tr[data-row]")]
    return pd.DataFrame(rows, columns=columns, dtype=object)  # None stays None, not NaN


@pytest.mark.parametrize("name", ["paired", "labels_saved", "paired_count", "paired_boxes", "paired_ap"])
def test_the_pages_tables_equal_the_csv_files(page, name):
    browser, out = page
    shown, csv = _page_table(browser, name), pd.read_csv(out / f"{name}.csv")
    assert list(shown.columns) == list(csv.columns) and len(shown) == len(csv) > 0
    for col in csv.columns:
        for got, want in zip(shown[col], csv[col]):
            if isinstance(want, float) and math.isnan(want):
                assert got is None, col
            elif isinstance(want, (float, np.floating)):
                assert got == pytest.approx(float(want), rel=1e-12, abs=1e-15), col
            else:
                assert got == want, col
    # What a reader sees is the Markdown report's string of each cell.
    md = (out / "report.md").read_text()
    first = browser.find_elements("css selector", f"#table-{name} tr[data-row]")[0]
    cells = [td.text for td in first.find_elements("tag name", "td")]
    assert "| " + " | ".join(cells) + " |" in md


def test_an_experiments_page_loads_and_draws_its_picks(browser, tmp_path):
    from alwork.pool import open_db, transaction
    from alwork.study.html_report import experiment_page, write_html

    build_study(tmp_path, seeds={"mi": (0,)}, full=False).dispose()
    engine = open_db(f"sqlite:///{tmp_path}/pg.sqlite")
    try:
        with transaction(engine, read_only=True) as s:
            path = write_html(experiment_page(s, "pg-mi-s0", detect_top=0), tmp_path / "exp")
    finally:
        engine.dispose()
    browser.get(path.as_uri())
    assert [e for e in browser.get_log("browser") if e["level"] == "SEVERE"] == []
    assert browser.title == "Experiment pg-mi-s0"
    assert browser.find_elements("css selector", "table.data[id^='table-']") == []  # nothing to compare
    assert _drawn_pixels(browser, "curve-canvas") > 1000 and _drawn_pixels(browser, "bev-canvas") > 3000
    assert browser.find_element("id", "frame-key").text == "frame: pool_urban/000011"
