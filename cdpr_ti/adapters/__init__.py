"""Adapters from the applications to the outside: Rerun recordings, PNG summaries, hardware."""
