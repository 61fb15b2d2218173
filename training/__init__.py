"""Lightning training of the learned prior (the package ``tpm_torch`` never imports this)."""
