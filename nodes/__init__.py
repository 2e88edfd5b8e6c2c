"""spikeloop processes on the bus: one module per node, each a short loop on the node runtime."""
