"""Stage 6: closed-loop simulation: the loop engine, simulate, verdicts, reference signals, the PID baseline."""
