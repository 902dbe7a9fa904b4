"""``python -m carslam`` is the ``carslam`` command."""

import sys

from carslam.cli import main

sys.exit(main())
