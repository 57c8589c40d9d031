"""The LaloEnv environment and its parts (one file per concept)."""
