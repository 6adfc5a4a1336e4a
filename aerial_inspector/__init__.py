"""The project's one entry point (cli.py); the code lives in aerial_common, flightsim, recon and review."""
