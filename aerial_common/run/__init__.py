"""The run directory contract: what `recon run` writes and `review` reads (layout.py: paths, manifest,
stage reports; frames.py: the frames table; atomic.py: how every artifact is written).
docs/run-layout.md is the prose version."""
