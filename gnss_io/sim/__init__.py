"""Urban-canyon scenario simulator: writes labelled logs in the fgo MCAP format (``fgo-sim``)."""
