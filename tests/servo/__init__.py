"""Tests of loop_core.servo."""
