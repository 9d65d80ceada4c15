"""``python -m tmscal`` is the ``tmscal`` command."""

from tmscal.cli.main import main

main()
