"""Protocols that score detectors: detection (this package's `detection`), restart, timing, ablation."""
