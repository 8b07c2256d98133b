"""The `awam` command line: one entry point that dispatches to each package's subcommand module."""
