"""Lightning wing: filled in by its issue."""
