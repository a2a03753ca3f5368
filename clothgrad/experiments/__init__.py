"""The paper's experiments (DESIGN §4), run from ``clothgrad experiment NAME``."""
