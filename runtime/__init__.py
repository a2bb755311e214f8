"""The virtual microgrid: plant process, launcher/supervisor, bus adapters and recording."""
