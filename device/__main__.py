"""`python -m device ...` is `afo-device ...`."""

import sys

from device.cli import main

sys.exit(main())
