"""``python -m mocapbench.daemon.cli``: the ``mocapbench`` command (for child processes)."""

from mocapbench.daemon.cli import main

main()
