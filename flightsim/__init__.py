"""flightsim: closed-loop simulation of a multi-drone inspection mission that writes the flight log
contract recon reads (docs/log-format.md). See flightsim/README.md for the parts and how they compose."""
