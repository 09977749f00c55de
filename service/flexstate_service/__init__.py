"""flexstate's streaming daemon: sources, ring buffer, workers, Zenoh I/O, config and the CLI."""

__all__: list[str] = []
