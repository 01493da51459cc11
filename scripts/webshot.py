"""Screenshots of the Rerun web viewer in a headless browser, and what their pixels show.

Used by ``tests/test_viewer.py`` and ``scripts/screenshots.py``. The recipe that works on a
headless host (FACTS, "Rerun web viewer on a headless host"): Debian's Chromium driven by
Playwright (``pip install playwright``; never ``playwright install``, which downloads a browser of
its own and fails offline), WebGL2 on SwiftShader, the page URL carrying the data address
(``?url=``), and patience: software rendering draws the first frame after 10-25 s.

Pixels, not file sizes: a plot line on the viewer's white plot background is its series colour
blended with white by its coverage (a 1.5 px line at a fractional height covers two rows by
~75 %), so ``line_mask`` matches "the colour at coverage a, over the background" rather than the
exact colour, and ``longest_run`` finds horizontal lines (the S_I / S_A band edges are flat).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

Image = npt.NDArray[np.uint8]  # (h, w, 3) RGB

#: flags for Chromium without a GPU, as root, on a host with no outside network
CHROMIUM_ARGS = (
    "--no-sandbox", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--no-first-run", "--disable-quic",
)
#: screenshots that differ in fewer pixels than this are "the same" (the page has settled)
STABLE_FRACTION = 0.002
#: ... this many times in a row (a recording loads slowly here: ~2 min for 8 s of a run at
#: 1600x900, the time cursor and the plots moving all along)
STABLE_SHOTS = 2
SCREENSHOT_TIMEOUT_S = 60.0
CANDIDATES = ("/usr/bin/chromium", "/usr/bin/chromium-browser", "/usr/bin/google-chrome")

# the tracking dashboard's colours (teleop.recording.columns: BAND_I, BAND_A, BOUND)
S_I_RGB = (60, 160, 60)
S_A_RGB = (40, 110, 200)
BOUND_RGB = (200, 60, 60)


def chromium_path() -> str | None:
    """Debian's Chromium (or ``$TELEOP_CHROMIUM``), if installed."""
    env = os.environ.get("TELEOP_CHROMIUM")
    if env:
        return env if Path(env).is_file() else None
    for c in CANDIDATES:
        if Path(c).is_file():
            return c
    for name in ("chromium", "chromium-browser"):
        found = shutil.which(name)
        if found:
            return found
    return None


def unavailable() -> str | None:
    """Why no browser screenshot can be taken here (None: it can)."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return ("the Python package playwright is not installed "
                "(scripts/install_browser.sh .venv installs it)")
    if chromium_path() is None:
        env = os.environ.get("TELEOP_CHROMIUM")
        if env:
            return f"TELEOP_CHROMIUM={env} is not a file"
        return ("no Chromium at /usr/bin/chromium (scripts/install_browser.sh installs Debian's "
                "chromium; set TELEOP_CHROMIUM to use another)")
    return None


@contextlib.contextmanager
def browser() -> Iterator[Any]:
    """A headless Chromium (Playwright ``Browser``), closed on exit."""
    from playwright.sync_api import sync_playwright

    exe = chromium_path()
    if exe is None:
        raise RuntimeError(unavailable() or "no chromium")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, headless=True, args=list(CHROMIUM_ARGS),
                              timeout=60_000)
        try:
            yield b
        finally:
            b.close()


def decode_png(data: bytes) -> Image:
    import io

    from PIL import Image as PILImage

    with PILImage.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("RGB"), dtype=np.uint8)


def background(img: Image) -> npt.NDArray[np.int64]:
    """The most common colour (the plot background)."""
    flat = img.reshape(-1, 3).astype(np.int64)
    key = (flat[:, 0] << 16) | (flat[:, 1] << 8) | flat[:, 2]
    vals, counts = np.unique(key, return_counts=True)
    k = int(vals[np.argmax(counts)])
    return np.array([(k >> 16) & 255, (k >> 8) & 255, k & 255], np.int64)


def line_mask(img: Image, rgb: tuple[int, int, int], *, tol: float = 12.0,
              min_coverage: float = 0.45, bg: npt.NDArray[np.int64] | None = None
              ) -> npt.NDArray[np.bool_]:
    """Pixels that are ``rgb`` drawn over the background at coverage >= ``min_coverage``."""
    im = img.astype(np.float64)
    b = (background(img) if bg is None else bg).astype(np.float64)
    c = np.asarray(rgb, np.float64)
    d = c - b  # pixel = b + a * d
    dd = float(d @ d)
    if dd < 1.0:
        return np.zeros(img.shape[:2], bool)
    a = ((im - b) @ d) / dd
    resid = np.abs(im - (b + a[..., None] * d)).max(axis=2)
    out: npt.NDArray[np.bool_] = (a >= min_coverage) & (a <= 1.08) & (resid <= tol)
    return out


def longest_run(mask: npt.NDArray[np.bool_]) -> int:
    """The longest horizontal run of True in any row."""
    best = 0
    for row in mask[mask.sum(axis=1) > best]:
        d = np.diff(np.concatenate([[0], row.astype(np.int8), [0]]))
        starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
        if len(starts):
            best = max(best, int((ends - starts).max()))
    return best


@dataclass
class Bands:
    """What a tracking-dashboard screenshot shows of the error plot."""

    width: int
    s_i_run: int  # longest horizontal run of the S_I colour (a band edge r_I)
    s_a_run: int
    bound_px: int  # pixels of the bound / envelope colour

    def drawn(self, frac: float = 0.3) -> bool:
        """Both band edges drawn as lines across most of a plot, and the envelope."""
        w = frac * self.width
        return self.s_i_run >= w and self.s_a_run >= w and self.bound_px >= w

    def __str__(self) -> str:
        return (f"S_I run {self.s_i_run} px, S_A run {self.s_a_run} px, envelope/bound "
                f"{self.bound_px} px (of width {self.width})")


def bands_of(img: Image) -> Bands:
    bg = background(img)
    return Bands(width=int(img.shape[1]),
                 s_i_run=longest_run(line_mask(img, S_I_RGB, bg=bg)),
                 s_a_run=longest_run(line_mask(img, S_A_RGB, bg=bg)),
                 bound_px=int(line_mask(img, BOUND_RGB, bg=bg).sum()))


@dataclass
class Shot:
    """The outcome of ``shoot``: the last screenshot and when the check first passed."""

    ok: bool
    png: bytes
    image: Image
    #: from the page load (or the before_data call) to the first screenshot that passed
    seconds_to_ok: float | None
    seconds_to_canvas: float | None
    tries: int
    log: list[str] = field(default_factory=list)
    first_png: bytes | None = None  # the first screenshot after the canvas appeared
    seconds_to_stable: float | None = None  # with ``stable``: when the page stopped changing


def _screenshot(page: Any, tries: int = 3) -> bytes:
    """A screenshot, with retries: a page busy ingesting under software rendering can miss
    Playwright's deadline."""
    for i in range(tries):
        try:
            png: bytes = page.screenshot(timeout=SCREENSHOT_TIMEOUT_S * 1000)
            return png
        except Exception:  # playwright's TimeoutError
            if i == tries - 1:
                raise
    raise AssertionError("unreachable")


def shoot(b: Any, url: str, *, check: Callable[[Image], bool], timeout_s: float = 90.0,
          viewport: tuple[int, int] = (1280, 720), settle_s: float = 0.0, poll_s: float = 2.0,
          before_data: Callable[[], None] | None = None, blank_wait_s: float = 6.0,
          stable: bool = False) -> Shot:
    """Open ``url``; once the viewer's canvas is there, screenshot every ``poll_s`` until
    ``check(image)`` holds (or ``timeout_s``), then wait ``settle_s`` more and take the final
    screenshot. With ``before_data``: first wait ``blank_wait_s``, keep that screenshot
    (``first_png``: the page before any data), then call ``before_data()`` (which starts the
    logging) and poll. With ``stable``: after the check passed, also wait (within the timeout)
    until two screenshots in a row barely differ (a recording still loading moves the time
    cursor and the plots)."""
    page = b.new_page(viewport={"width": viewport[0], "height": viewport[1]})
    log: list[str] = []
    page.on("console", lambda m: log.append(f"{m.type}: {m.text}"[:300]))
    try:
        t0 = time.monotonic()
        deadline = t0 + timeout_s
        page.goto(url, timeout=timeout_s * 1000)
        t_canvas: float | None = None
        try:
            page.wait_for_selector("#the_canvas_id",
                                   timeout=max(1.0, deadline - time.monotonic()) * 1000)
            t_canvas = time.monotonic() - t0
        except Exception as e:  # playwright's TimeoutError
            log.append(f"no canvas: {e}")
        first: bytes | None = None
        if before_data is not None:
            time.sleep(blank_wait_s)
            first = _screenshot(page)
            t0 = time.monotonic()  # the time to a drawn frame counts from the data's start
            deadline = max(deadline, t0 + timeout_s / 2)
            before_data()
        tries = 0
        png = _screenshot(page)
        first = first or png
        img = decode_png(png)
        t_ok: float | None = None
        t_stable: float | None = None
        while True:
            tries += 1
            if check(img):
                t_ok = time.monotonic() - t0
                break
            if time.monotonic() + poll_s > deadline:
                break
            time.sleep(poll_s)
            png = _screenshot(page)
            img = decode_png(png)
        if t_ok is not None and stable:
            same = 0
            while time.monotonic() + poll_s < deadline:
                time.sleep(poll_s)
                png2 = _screenshot(page)
                img2 = decode_png(png2)
                changed = float(np.mean(np.any(img2 != img, axis=2))) if img2.shape == \
                    img.shape else 1.0
                png, img = png2, img2
                tries += 1
                same = same + 1 if changed < STABLE_FRACTION else 0
                if same >= STABLE_SHOTS and check(img):
                    t_stable = time.monotonic() - t0
                    break
        if t_ok is not None and settle_s > 0:
            time.sleep(settle_s)
            png = _screenshot(page)
            img = decode_png(png)
        return Shot(ok=t_ok is not None and (t_stable is not None or not stable), png=png,
                    image=img, seconds_to_ok=t_ok, seconds_to_canvas=t_canvas, tries=tries,
                    log=log, first_png=first, seconds_to_stable=t_stable)
    finally:
        page.close()


def robots_px(img: Image, *, left_frac: float = 0.4, top_frac: float = 0.62) -> int:
    """Pixels of the planar2 robots' links in the tracking dashboard's 3D view (its top-left
    part, where no plot is): the fewer of the blue (link 1) and the orange (link 2) ones, which
    the shading lightens or darkens, hence by hue. > 0: the 3D robots are drawn."""
    h, w = img.shape[:2]
    reg = img[: int(h * top_frac), : int(w * left_frac)].astype(np.int64)
    r, b = reg[..., 0], reg[..., 2]
    blue = int(((b - r > 60) & (b > 150)).sum())
    orange = int(((r - b > 80) & (r > 180)).sum())
    return min(blue, orange)


@dataclass
class Stability:
    """What a stability-dashboard screenshot shows: the bounds (V's, dbar, taubar) in red."""

    width: int
    bound_px: int
    bound_run: int  # the longest horizontal red run (dbar and the torque bounds are flat)
    dark_px: int  # V(t) is black

    def drawn(self, frac: float = 0.25) -> bool:
        return self.bound_px >= 2 * frac * self.width and self.bound_run >= frac * self.width \
            and self.dark_px >= frac * self.width

    def __str__(self) -> str:
        return (f"bound colour {self.bound_px} px (longest run {self.bound_run} px), "
                f"V colour {self.dark_px} px (of width {self.width})")


def stability_of(img: Image) -> Stability:
    bg = background(img)
    red = line_mask(img, BOUND_RGB, bg=bg)
    dark = (img.astype(np.int64).max(axis=2) <= 40)  # V is drawn black, 2 px wide
    return Stability(width=int(img.shape[1]), bound_px=int(red.sum()), bound_run=longest_run(red),
                     dark_px=int(dark.sum()))
