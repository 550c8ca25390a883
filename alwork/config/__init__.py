"""Configuration: reading and checking TOML, and the tree of settings sections."""
