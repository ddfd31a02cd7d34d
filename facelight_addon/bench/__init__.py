"""Benchmarks that print figures: `bench fit`, `bench lights`."""
