"""Tests of loop_core.compare."""
