"""The cellscan command line."""
def main() -> None:
    """Entry point."""

