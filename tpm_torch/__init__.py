"""tpm-torch."""
