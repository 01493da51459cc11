"""Regenerate the README's dashboard screenshots (``docs/img/tracking.png``,
``docs/img/stability.png``) from a real run.

    .venv/bin/python scripts/screenshots.py [--rrd RUN.rrd] [--scenario scenarios/demo.toml]

Without ``--rrd`` it records ``teleop run SCENARIO --save`` first. Each dashboard is opened by
the ``rerun`` web viewer bound to 127.0.0.1 (the file and the dashboard's .rbl), in Debian's
Chromium driven by Playwright (``scripts/install_browser.sh`` installs both); the screenshot is
taken once its pixels show the plots (the S_I band edge, the bounds in red, the 3D robots) and
the page has stopped changing (the whole file loaded: ~2 min per dashboard under software
rendering). Exit 0 when every screenshot passed its
pixel check; 1 otherwise (the PNGs are written anyway, for a look); 2 when no browser.
"""

from __future__ import annotations

import argparse
import io
import subprocess
import sys
import tempfile
import time
import urllib.parse
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
sys.path.insert(0, str(ROOT))

import webshot  # noqa: E402

MAX_BYTES = 400_000


def record(scenario: Path, out: Path, timeout_s: float) -> None:
    argv = [sys.executable, "-m", "teleop.cli", "run", str(scenario), "--quiet", "--save", str(out)]
    print(f"recording: {' '.join(argv[2:])}", flush=True)
    r = subprocess.run(argv, cwd=ROOT, stdin=subprocess.DEVNULL, capture_output=True, text=True,
                       timeout=timeout_s)
    if r.returncode != 0:
        raise SystemExit(f"teleop run failed ({r.returncode}):\n{r.stderr[-2000:]}")


def serve(rrd: Path, rbl: Path, log: Path) -> tuple[subprocess.Popen[bytes], str]:
    from teleop.recording.viewer import (
        SERVER_START_TIMEOUT_S,
        free_port,
        rerun_cli_path,
        wait_port,
    )

    grpc, web = free_port(), free_port()
    argv = [str(rerun_cli_path()), "--web-viewer", "--bind", "127.0.0.1", "--port", str(grpc),
            "--web-viewer-port", str(web), "--server-memory-limit", "1GiB", str(rrd), str(rbl)]
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=log.open("wb"),
                            stderr=subprocess.STDOUT, start_new_session=True)
    try:
        wait_port("127.0.0.1", web, SERVER_START_TIMEOUT_S, proc)
        wait_port("127.0.0.1", grpc, SERVER_START_TIMEOUT_S, proc)
    except BaseException:
        stop(proc)
        raise
    q = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")
    return proc, f"http://127.0.0.1:{web}/?url={q}"


def stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)


def save_png(png: bytes, out: Path) -> int:
    """Write the screenshot, re-encoded smaller (a 256-colour palette if it must) to stay
    under MAX_BYTES."""
    from PIL import Image

    im = Image.open(io.BytesIO(png)).convert("RGB")
    buf = io.BytesIO()
    im.save(buf, format="PNG", optimize=True)
    if buf.tell() > MAX_BYTES:
        buf = io.BytesIO()
        im.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(buf, format="PNG",
                                                                      optimize=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(buf.getvalue())
    return buf.tell()


Check = Callable[[webshot.Image], bool]
Describe = Callable[[webshot.Image], str]


def _tracking_ok(im: webshot.Image) -> bool:
    # the S_I edge, the envelope and the robots; S_A may lie under S_I (r_A = r_I)
    b = webshot.bands_of(im)
    return b.s_i_run >= 0.3 * b.width and b.bound_px >= 0.3 * b.width and \
        webshot.robots_px(im) >= 300


def _tracking_say(im: webshot.Image) -> str:
    return f"{webshot.bands_of(im)}; 3D robots {webshot.robots_px(im)} px"


def checks(name: str) -> tuple[Check, Describe]:
    """(check(image), describe(image)) of one dashboard."""
    if name == "tracking":
        return _tracking_ok, _tracking_say
    if name == "stability":
        return (lambda im: webshot.stability_of(im).drawn(),
                lambda im: str(webshot.stability_of(im)))
    return (lambda im: True), (lambda im: "no pixel check for this dashboard")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rrd", type=Path, help="use this recording (default: record one)")
    p.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "demo.toml")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "img")
    p.add_argument("--size", default="1600x900", help="browser viewport WxH")
    p.add_argument("--settle-s", type=float, default=3.0,
                   help="wait this long after the check passed before the final screenshot")
    p.add_argument("--timeout-s", type=float, default=400.0,
                   help="per dashboard: until drawn and settled (loading takes ~2 min here)")
    p.add_argument("dashboards", nargs="*", default=["tracking", "stability"])
    a = p.parse_args(argv)
    why = webshot.unavailable()
    if why:
        print(f"screenshots: no headless browser: {why}", file=sys.stderr)
        return 2
    import dashboards

    w, h = (int(x) for x in a.size.lower().split("x"))
    failed = []
    with tempfile.TemporaryDirectory(prefix="teleop-shots-") as tmp_s:
        tmp = Path(tmp_s)
        rrd = a.rrd
        if rrd is None:
            rrd = tmp / "run.rrd"
            record(a.scenario, rrd, timeout_s=600)
        rbls = dict(zip(a.dashboards, dashboards.save_all(tmp, a.dashboards), strict=True))
        with webshot.browser() as b:
            for name, rbl in rbls.items():
                proc, url = serve(rrd, rbl, tmp / f"{name}.server.log")
                try:
                    ok, say = checks(name)
                    t0 = time.monotonic()
                    shot = webshot.shoot(b, url, check=ok, timeout_s=a.timeout_s,
                                         viewport=(w, h), settle_s=a.settle_s,
                                         stable=True)
                finally:
                    stop(proc)
                out = a.out / f"{name}.png"
                size = save_png(shot.png, out)
                desc = say(shot.image)
                nan = float("nan")
                print(f"{name}: {'ok' if shot.ok else 'NOT DRAWN OR NOT SETTLED'} "
                      f"(canvas {shot.seconds_to_canvas or nan:.1f} s, first drawn "
                      f"{shot.seconds_to_ok or nan:.1f} s, settled "
                      f"{shot.seconds_to_stable or nan:.1f} s, {time.monotonic() - t0:.0f} s in "
                      f"all); {desc}; {out} "
                      f"{size / 1e3:.0f} KB", flush=True)
                if not shot.ok:
                    failed.append(name)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
