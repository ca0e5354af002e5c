"""`python -m service.client ...`: the command line of service.client.cli."""

import sys

from service.client.cli import main

sys.exit(main())
