"""``python -m slave_site SCENARIO.toml --connect ENDPOINT ...``: the slave site process."""

from __future__ import annotations

from slave_site.scenes import make_scene
from teleop.site.main import site_main


def main(argv: list[str] | None = None) -> int:
    return site_main("slave", argv, lambda plan, robot, gui: make_scene(plan, robot))


if __name__ == "__main__":
    raise SystemExit(main())
