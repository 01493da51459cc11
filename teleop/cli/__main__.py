"""``python -m teleop.cli``: the ``teleop`` command."""

from teleop.cli.main import entry

if __name__ == "__main__":
    entry()
