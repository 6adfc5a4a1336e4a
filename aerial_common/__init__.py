"""Pieces shared by flightsim, recon and review: strict configuration and frame/rotation conventions."""
