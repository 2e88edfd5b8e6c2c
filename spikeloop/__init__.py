"""spikeloop: closed-loop control of spiking neuronal networks (science core, no I/O)."""
