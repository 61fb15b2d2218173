"""``python -m tpm_torch.cli``: the ``tpm`` command."""

import sys

from . import main

sys.exit(main())
