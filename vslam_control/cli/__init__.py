"""Command-line entry points; each turns ConfigError into one line on stderr and exit code 2."""
