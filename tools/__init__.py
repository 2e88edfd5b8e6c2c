"""spikeloop one-shot tools: each a verb of `spikeloop` (add_arguments + main), and the recording library they share."""
