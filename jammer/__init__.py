"""The jammer: DoS schedules and their statistics; the medium process (qnash.jammer.medium)."""
