"""The simulator: all N players in one process (simulate), what a lockstep run records,
played (simrecord: simulate --out and replay --verify), the whole emulation in one process
over the in-memory bus (inprocess), and sweeps of simulations (sweep)."""
