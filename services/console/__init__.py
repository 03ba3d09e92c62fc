"""The operator console: a web page with the live FOB view, guidance overlay, zone, cue,
distance, procedure phase, faults, health and an e-stop; and an MCAP replay mode."""
