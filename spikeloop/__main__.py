"""`python -m spikeloop <command>`: the same as the `spikeloop` command."""

import sys

from spikeloop.tools.cli import main

sys.exit(main())
