"""The coordinator: the clock and the recorder; also the in-process simulator."""
