"""``python -m rig.cli``: the same as the ``rig`` console script."""

import sys

from roller_rig.rig.cli import main

sys.exit(main())
