"""Reading, decoding and analysing recorded CAN logs (python-can formats, fast paths for bulk work)."""
