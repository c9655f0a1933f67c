"""`python3 -m cmarl ...`: the same as the `cmarl` command."""

import sys

from cmarl.cli import main

sys.exit(main())
