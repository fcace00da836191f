"""The `salsa` command-line tool."""
