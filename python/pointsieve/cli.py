"""``python -m pointsieve.cli ARGS``: the ``pointsieve`` command line, from the native module
(the binary's own code compiled into it), so that a machine with only the package
installed runs every command, the steps of a sharded run included. Exits with the
binary's exit code."""

import sys

from . import _native


def main(argv=None):
    """Runs the command line on ``argv`` (default: this process's arguments)."""
    args = sys.argv[1:] if argv is None else list(argv)
    return _native.run(["pointsieve", *args])


if __name__ == "__main__":
    sys.exit(main())
