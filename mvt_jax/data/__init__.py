"""Batched data collection on device, and dataset files that can be regenerated bit for bit."""
