"""How fast a report page opens: load it in headless Chromium and print the navigation
timings, the JSON.parse of its data and one click on its second pick (milliseconds).

    python scripts/page_timing.py reports/demo/report.html [--runs 2] [--screenshot docs/report_page.png]

``--screenshot`` saves the whole page (1280 px wide, as tall as the page) after the timings.

Needs Chromium, its driver and selenium (docs/report.md, "Browser tests").
"""

from __future__ import annotations

import argparse
import os
import shutil
from pathlib import Path

TIMINGS = """
const n = performance.getEntriesByType('navigation')[0];
const t = performance.now(); JSON.parse(document.getElementById('alwork-data').textContent);
const parse = performance.now() - t;
const b = document.querySelectorAll('#pick-list button'); let click = null;
if (b.length > 1) { const t2 = performance.now(); b[1].click(); click = performance.now() - t2; }
return {file_read: n.responseEnd, load: n.loadEventEnd, json_parse: parse, click_second_pick: click};
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("page", type=Path)
    parser.add_argument("--runs", type=int, default=2)
    parser.add_argument("--screenshot", type=Path, default=None, help="PNG of the whole page")
    args = parser.parse_args()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1300,2400"):
        opts.add_argument(arg)
    opts.binary_location = os.environ.get("ALWORK_CHROMIUM") or shutil.which("chromium") or "chromium"
    driver = os.environ.get("ALWORK_CHROMEDRIVER") or shutil.which("chromedriver") or "chromedriver"
    browser = webdriver.Chrome(service=Service(driver), options=opts)
    try:
        print(f"{args.page}: {args.page.stat().st_size / 1e6:.2f} MB")
        for _ in range(args.runs):
            browser.get(args.page.resolve().as_uri())
            t = browser.execute_script(TIMINGS)
            print("  " + ", ".join(f"{k} {v:.0f} ms" if v is not None else f"{k} n/a" for k, v in t.items()))
        if args.screenshot is not None:
            _screenshot(browser, args.screenshot)
    finally:
        browser.quit()


def _screenshot(browser, path: Path) -> None:
    """The whole page as one PNG: the window is resized to the page's height first, since
    a headless screenshot covers only the window."""
    height = browser.execute_script("return document.documentElement.scrollHeight")
    browser.set_window_size(1280, int(height) + 100)
    path.parent.mkdir(parents=True, exist_ok=True)
    browser.save_screenshot(str(path))
    print(f"  screenshot {path} (1280 x {int(height) + 100} px)")


if __name__ == "__main__":
    main()
