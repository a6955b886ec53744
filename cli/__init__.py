"""Command-line entry points: argument parsing and calls into btc_prep / btc_model, nothing more."""
