"""CLI commands that work on recorded MCAP traces. Registered on qnash.cli.app."""
