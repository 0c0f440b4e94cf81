"""``python -m particlepred.cli``."""

import sys

try:
    from particlepred.cli import main

    sys.exit(main())
except KeyboardInterrupt:  # Ctrl-C during the imports, before main() can catch it
    print("particlepred: interrupted", file=sys.stderr)
    sys.exit(130)
