"""Tests of loop_core.data."""
