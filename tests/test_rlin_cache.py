"""``teleop.rlin_cache``: r_lin read back from the cache is the number computed, bit for bit, and
a plan that finds it there never imports scipy.optimize to print a summary (start-up, issue 15)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from teleop import rlin_cache
from teleop.plan import make_plan
from teleop.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "scenarios" / "demo.toml"


def test_a_stored_r_lin_is_primed_into_the_next_plan(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TELEOP_CACHE_DIR", str(tmp_path))
    p = make_plan(load_scenario(DEMO))
    assert "_r_lin" not in p.cert.__dict__  # nothing cached yet: computed on first use
    r, at = p.cert.r_lin, p.cert.r_lin_at
    assert r is not None and r > 0
    rlin_cache.store(p.cert)
    (f,) = (tmp_path / "r_lin").glob("*.json")
    again = make_plan(load_scenario(DEMO))
    assert "_r_lin" in again.cert.__dict__
    assert again.cert.r_lin == r and again.cert.r_lin_at == at  # exactly
    # other gains: another key, nothing primed
    other = make_plan(load_scenario(DEMO, {"controller.P": 11.0}))
    assert "_r_lin" not in other.cert.__dict__
    # a broken file is recomputed, not believed
    f.write_text("{not json")
    assert not rlin_cache.prime(make_plan(load_scenario(DEMO)).cert)


def test_a_cached_r_lin_needs_no_scipy_optimize(tmp_path: Path) -> None:
    env_code = (f"import os; os.environ['TELEOP_CACHE_DIR'] = {str(tmp_path)!r}\n"
                "import sys\n"
                "from teleop import rlin_cache\n"
                "from teleop.plan import make_plan\n"
                "from teleop.scenario import load_scenario\n"
                f"p = make_plan(load_scenario({str(DEMO)!r}))\n"
                "r = p.cert.r_lin\n"
                "rlin_cache.store(p.cert)\n"
                "print(r, 'scipy.optimize' in sys.modules)\n")
    first = subprocess.run([sys.executable, "-c", env_code], capture_output=True, text=True,
                           cwd=ROOT, timeout=120)
    second = subprocess.run([sys.executable, "-c", env_code], capture_output=True, text=True,
                            cwd=ROOT, timeout=120)
    r1, loaded1 = first.stdout.split()
    r2, loaded2 = second.stdout.split()
    assert r1 == r2 and loaded1 == "True" and loaded2 == "False"
