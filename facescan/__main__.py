"""`python -m facescan` is the `facescan` command."""

import sys

from facescan.station.cli import main

sys.exit(main())
