"""``python -m pi2_dist.cli``: the ``pi2`` command."""

from pi2_dist.cli import main

main()
