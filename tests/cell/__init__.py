"""Tests of loop_core.cell."""
