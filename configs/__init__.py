"""Built-in scene files (TOML), installed as warp_tumbler.configs."""
