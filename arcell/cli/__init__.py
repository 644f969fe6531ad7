"""The `arcell` command line."""
