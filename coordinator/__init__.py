"""The coordinator process: the clock and the recorder (node, process), the MCAP writer, the history a restarted player rebuilds from, and the run summary."""
