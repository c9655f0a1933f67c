"""`python3 -m cmarl ...`: the same as the `cmarl` command."""

import sys

from .cli import main

sys.exit(main())
