"""`python -m facescan` is the `facescan` command."""

import sys

from facescan.cli import main

sys.exit(main())
