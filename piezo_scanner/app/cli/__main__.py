"""`python -m piezo_scanner.app.cli`: the command line."""

import sys

from piezo_scanner.app.cli import main

sys.exit(main())
