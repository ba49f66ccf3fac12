r"""
Checks the browser app in a real browser: headless Chromium (Debian's, driven by selenium through Debian's
chromedriver) loads the page at `--url`, clicks the Motorcycle example, runs it, waits for the disparity and the 3D
view, saves a screenshot and checks that the page shows the disparity and a 3D canvas that is not empty. Exit code 0
when it does, 1 when not (the screenshot is saved either way). `scripts/check_app_in_browser.sh` installs the browser,
starts the app and runs this:

    python scripts/check_app_in_browser.py --url http://127.0.0.1:7860 \
        --screenshot docs/images/app.png
"""

from __future__ import annotations

import argparse
import io
import sys
import time

import numpy as np
import PIL.Image
from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By
from selenium.webdriver.support import expected_conditions
from selenium.webdriver.support.ui import WebDriverWait

WINDOW = (1400, 1350)
MIN_CANVAS_COLOURS = 50
"""A 3D view showing points has many colours; an empty one (its background) has a handful."""


def start_browser() -> webdriver.Chrome:
    options = webdriver.ChromeOptions()
    options.binary_location = "/usr/bin/chromium"
    for flag in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", f"--window-size={WINDOW[0]},{WINDOW[1]}",
                 "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"):  # fmt: skip
        options.add_argument(flag)  # WebGL in software (SwiftShader): a headless machine has no GPU
    return webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=options)


def colours_of(png: bytes) -> int:
    """How many distinct colours a screenshot (PNG bytes) holds."""
    pixels = np.asarray(PIL.Image.open(io.BytesIO(png)).convert("RGB")).reshape(-1, 3)
    return len(np.unique(pixels, axis=0))


def check(url: str, screenshot: str, timeout: float) -> list[str]:
    """Runs the example on the page; returns what is wrong (nothing when the page works)."""
    browser = start_browser()
    problems = []
    try:
        browser.get(url)
        wait = WebDriverWait(browser, 60)
        example = wait.until(
            expected_conditions.element_to_be_clickable(
                (By.CSS_SELECTOR, "#example button, #example tr.tr-body, #example .gallery-item")
            )
        )
        example.click()
        time.sleep(2)  # the example's files load into the inputs
        browser.find_element(By.CSS_SELECTOR, "#run").click()
        started = time.perf_counter()
        WebDriverWait(browser, timeout).until(
            lambda page: (
                page.find_elements(By.CSS_SELECTOR, "#disparity img")
                and page.find_elements(By.CSS_SELECTOR, "#view canvas")
            )
        )
        print(f"the disparity and the 3D view appeared after {time.perf_counter() - started:.0f} s")
        time.sleep(5)  # the viewer loads the points and renders
        canvas = browser.find_element(By.CSS_SELECTOR, "#view canvas")
        browser.execute_script(
            "arguments[0].scrollIntoView({block: 'center'});", browser.find_element(By.CSS_SELECTOR, "#disparity")
        )
        time.sleep(1)
        colours = colours_of(canvas.screenshot_as_png)
        print(f"3D canvas: {canvas.size['width']}x{canvas.size['height']} px, {colours} colours")
        if colours < MIN_CANVAS_COLOURS:
            problems.append(f"the 3D canvas looks empty ({colours} colours, fewer than {MIN_CANVAS_COLOURS})")
        image = browser.find_element(By.CSS_SELECTOR, "#disparity img")
        if not browser.execute_script("return arguments[0].complete && arguments[0].naturalWidth > 0", image):
            problems.append("the disparity image did not load")
        errors = [element.text for element in browser.find_elements(By.CSS_SELECTOR, ".toast-body.error, .error")]
        problems.extend(f"the page shows an error: {text}" for text in errors if text.strip())
    except Exception as error:  # a timeout or a missing element: say so, keep the screenshot
        problems.append(f"{type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}")
    finally:
        browser.execute_script("window.scrollTo(0, 0);")
        browser.save_screenshot(screenshot)
        browser.quit()
    return problems


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--url", default="http://127.0.0.1:7860", help="the app's address")
    parser.add_argument("--screenshot", default="app.png", help="where to save the page's screenshot (PNG)")
    parser.add_argument("--timeout", type=float, default=600, help="seconds to wait for the example's result")
    args = parser.parse_args()
    problems = check(args.url, args.screenshot, args.timeout)
    for problem in problems:
        print(f"check_app_in_browser: {problem}", file=sys.stderr)
    print(f"screenshot: {args.screenshot}")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
