"""The shape of the imports (issue 13): a process does not know how it was started, and the
core does not know the command line, the lab or the dashboards.

Parsed with `ast`, so that an import inside a function counts as much as one at the top; then
each process entry point imported for real, which catches what the parse cannot (an import
done by a module the entry point pulls in from elsewhere)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: what only the command line (teleop/cli) and the lab (teleop/lab) may import
OUTSIDE_THE_CORE = ("teleop.cli", "teleop.lab")
PROCESSES = ("master_site", "slave_site", "netem")


def _module_of(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(path: Path, module: str | None = None) -> set[str]:
    """Every module `path` (the module `module`, by default named after its place in the
    project) imports, relative imports resolved, each with its parents (`from teleop.cli
    import run` names `teleop.cli.run`, `teleop.cli` and `teleop`)."""
    tree = ast.parse(path.read_text(), str(path))
    module = module or _module_of(path)
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*up, base] if base else up)
            names = [base, *(f"{base}.{a.name}" for a in node.names)]
        else:
            continue
        for n in names:
            parts = n.split(".")
            out.update(".".join(parts[:i]) for i in range(1, len(parts) + 1))
    return out


def process_files() -> list[Path]:
    return sorted(p for pkg in PROCESSES for p in (ROOT / pkg).rglob("*.py"))


def core_files() -> list[Path]:
    """teleop/ but its command line and its lab."""
    return sorted(p for p in (ROOT / "teleop").rglob("*.py")
                  if p.relative_to(ROOT / "teleop").parts[0] not in ("cli", "lab"))


def offenders(files: list[Path], forbidden: tuple[str, ...]) -> dict[str, list[str]]:
    bad: dict[str, list[str]] = {}
    for p in files:
        hits = sorted(m for m in imported_modules(p) if m in forbidden)
        if hits:
            bad[str(p.relative_to(ROOT))] = hits
    return bad


def test_the_parse_sees_imports_anywhere(tmp_path):
    """The checker itself: an import inside a function, a from-import and a relative one."""
    f = tmp_path / "probe.py"
    f.write_text("import json\n\ndef f():\n    from teleop.cli import run\n"
                 "    import dashboards.blueprints\n\nfrom . import flags\n")
    mods = imported_modules(f, "teleop.site.probe")
    assert {"teleop.cli", "teleop.cli.run", "dashboards", "teleop.site.flags"} <= mods
    assert "teleop.lab" not in mods


def test_no_process_and_nothing_in_the_core_imports_the_cli_or_the_lab():
    assert offenders(process_files() + core_files(), OUTSIDE_THE_CORE) == {}


def test_no_process_imports_the_dashboards():
    assert offenders(process_files(), ("dashboards",)) == {}


def test_nothing_in_the_core_imports_the_dashboards():
    assert offenders(core_files(), ("dashboards",)) == {}


def loaded_by(code: str) -> str:
    """What a fresh interpreter running ``code`` (which prints module names) prints."""
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    return p.stdout.strip()


@pytest.mark.parametrize("entry", ["master_site.__main__", "slave_site.__main__",
                                   "netem.__main__"])
def test_a_process_entry_point_loads_neither_the_cli_nor_the_lab(entry):
    code = (f"import sys, {entry}\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] == 'dashboards' or "
            "m == 'teleop.cli' or m.startswith(('teleop.cli.', 'teleop.lab')))\n"
            "print(' '.join(bad))\n")
    loaded = loaded_by(code)
    assert loaded == "", f"{entry} loads {loaded}"


def test_planning_a_run_does_not_load_scipy_optimize():
    """Start-up: scipy.optimize costs 0.3-1.3 s of a process's start on this machine; a site and
    the launcher plan a run with the constants from the cache and must not import it (only the
    design, a constants cache miss and r_lin need it)."""
    from teleop.plan import make_plan
    from teleop.scenario import load_scenario

    make_plan(load_scenario(ROOT / "scenarios" / "demo.toml"))  # the constants in the cache
    code = ("import sys\n"
            "from teleop.plan import make_plan\n"
            "from teleop.scenario import load_scenario\n"
            "import teleop.site.process, master_site.__main__, slave_site.__main__\n"
            "import netem.__main__\n"
            "make_plan(load_scenario('scenarios/demo.toml'))\n"
            "print(' '.join(sorted(m for m in sys.modules if m.startswith('scipy.optimize'))))\n")
    loaded = loaded_by(code)
    assert loaded == "", f"planning loads {loaded}"


def test_the_command_line_parser_loads_no_design_lab_or_plotting():
    """Start-up (issue 15): every `teleop` command builds the whole parser; what only one
    command needs (the design's scipy.optimize, the lab, matplotlib) is imported by that command,
    so `teleop run` does not pay for them."""
    code = ("import sys\n"
            "from teleop.cli.main import build_parser\n"
            "build_parser()\n"
            "print(' '.join(sorted(m for m in sys.modules if m.startswith(('scipy.optimize', "
            "'teleop.lab', 'teleop.theory.design', 'matplotlib')))))\n")
    loaded = loaded_by(code)
    assert loaded == "", f"the parser loads {loaded}"


def test_the_rerun_sdk_is_imported_only_through_teleop_recording_sdk():
    """``teleop.recording.sdk`` loads the SDK and pyarrow with their allocators' settings
    (each mimalloc reads them once, when it loads): a module that imported ``rerun`` or
    ``pyarrow`` itself could load one first, without them (the launcher's memory growth of
    issue 14)."""
    files = sorted(p for pkg in ("teleop", "dashboards", *PROCESSES)
                   for p in (ROOT / pkg).rglob("*.py"))
    bad = [str(p.relative_to(ROOT)) for p in files
           if p != ROOT / "teleop" / "recording" / "sdk.py"
           and {"rerun", "rerun_bindings", "pyarrow"} & imported_modules(p)]
    assert bad == []


def test_a_run_without_a_recording_does_not_load_the_rerun_sdk(tmp_path):
    """Start-up (issue 15): the SDK costs ~0.35 s of a process's start on this machine; a run
    that records nothing (`teleop run` without a sink, either engine's launcher) never loads
    it. Seen through ``-X importtime``, whatever way the command leaves."""
    p = subprocess.run([sys.executable, "-X", "importtime", "-c",
                        "from teleop.cli.main import entry; entry()", "run",
                        str(ROOT / "scenarios" / "demo.toml"), "--engine", "inproc",
                        "--duration", "0.05", "--quiet"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    loaded = {line.rsplit("|", 1)[-1].strip() for line in p.stderr.splitlines()
              if line.startswith("import time:")}
    assert "teleop.cli.run" in loaded or "teleop.cli.inproc" in loaded  # the premise
    assert not {"rerun", "rerun_bindings"} & loaded
