"""``python -m particlepred.cli``."""

import sys

from particlepred.cli import main

sys.exit(main())
