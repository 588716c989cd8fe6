"""``python -m index_builder.cli ARGS``: the same as ``vloc ARGS``."""

import sys

from index_builder.cli import main

sys.exit(main())
