"""``python -m bevkit`` (what ``torchrun --nproc_per_node=N -m bevkit train ...`` runs)."""

import sys

from bevkit.cli import main

sys.exit(main())
