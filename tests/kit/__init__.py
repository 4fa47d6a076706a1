"""Tests of loop_core.kit."""
