"""Trace tools: read, verify, replay, report on, watch and recover MCAP recordings of a run."""
