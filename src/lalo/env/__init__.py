"""The LaloEnv environment and its parts (one file per concept)."""
import warp as _wp

_wp.config.quiet = True  # no per-module load messages
