"""``python -m master_site SCENARIO.toml --connect ENDPOINT ...``: the master site process."""

from __future__ import annotations

from master_site.operators import make_operator
from teleop.site.main import site_main


def main(argv: list[str] | None = None) -> int:
    return site_main("master", argv, lambda plan, robot, gui: make_operator(plan, robot, gui=gui))


if __name__ == "__main__":
    raise SystemExit(main())
