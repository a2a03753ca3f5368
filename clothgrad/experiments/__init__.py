"""The paper's experiments (its §4), run from ``clothgrad experiment NAME``."""
