"""``python -m camteleop`` runs the CLI."""

import sys

from camteleop.cli import main

sys.exit(main())
