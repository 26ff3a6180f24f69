"""fieldgraph package."""
