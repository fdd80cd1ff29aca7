"""omniunet-bench: the paper's measurement protocol done right, our figures beside it."""

__version__ = "0.1.0"
