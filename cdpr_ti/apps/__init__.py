"""Applications: the work behind each CLI command, free of terminal I/O (progress via callbacks)."""
