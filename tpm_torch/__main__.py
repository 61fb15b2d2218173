"""``python -m tpm_torch ...`` runs the ``tpm`` command line (also under ``torchrun -m tpm_torch``)."""

from .cli import main

raise SystemExit(main())
