"""The two sites and the two directions between them: one vocabulary for the whole testbed.

A site sends on the direction named after it (``master`` -> ``master_to_slave``) and receives on
the other one.
"""

from __future__ import annotations

from typing import Final, Literal

Site = Literal["master", "slave"]
SITES: Final[tuple[Site, Site]] = ("master", "slave")
Direction = Literal["master_to_slave", "slave_to_master"]
DIRECTIONS: Final[tuple[Direction, Direction]] = ("master_to_slave", "slave_to_master")

_OUT: Final[dict[Site, Direction]] = {"master": "master_to_slave", "slave": "slave_to_master"}
_SENDER: Final[dict[Direction, Site]] = {"master_to_slave": "master", "slave_to_master": "slave"}


def other(site: Site) -> Site:
    return "slave" if site == "master" else "master"


def direction_out(site: Site) -> Direction:
    """The direction a site sends on."""
    return _OUT[site]


def direction_in(site: Site) -> Direction:
    """The direction a site receives on."""
    return _OUT[other(site)]


def sender(direction: Direction) -> Site:
    """The site that sends on a direction."""
    return _SENDER[direction]
