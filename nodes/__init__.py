"""spikeloop processes: one module per node, each with a short main()."""
