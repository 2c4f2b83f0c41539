"""``python -m ferro_art``: the same as the ``ferro-art`` command."""
import sys

from .cli import main

sys.exit(main())
