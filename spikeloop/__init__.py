"""spikeloop: closed-loop control of spiking neuronal networks (science core, no I/O)."""

import importlib.metadata

try:
    __version__ = importlib.metadata.version("spikeloop")
except importlib.metadata.PackageNotFoundError:  # running from a plain checkout
    __version__ = "0+unknown"
