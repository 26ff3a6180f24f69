"""tags package."""
