"""The package's version, on the bottom floor so that provenance records can read it without
importing the package's ``__init__`` (which registers the environments). Kept equal to
``pyproject.toml``'s ``version`` by tests/test_packaging.py."""

__version__ = "0.1.0"
