"""Tests of the hardware edge (backends, replay, safety) with SDK fakes."""
