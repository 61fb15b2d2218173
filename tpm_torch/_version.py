"""The package version (its own module, so that submodules need not import the package root)."""

__version__ = "0.1.0"
