"""What every service process needs around its protocol: command-line options, counters and
latency rings, CPU placement, signal handling."""
