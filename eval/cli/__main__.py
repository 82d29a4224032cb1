"""``python -m starbench.eval.cli ...`` runs the command line."""

import sys

from starbench.eval.cli._main import main

sys.exit(main())
